#!/usr/bin/env bash
# Times `monodist-bench --backend cuda` beside PyTorch's reference Monodepth2 step on one GPU,
# in one go, so that both figures come from the same card. Each run is its own process (a
# memory pool keeps what earlier runs allocated) and all share one kernel cache, so the first
# run of a shape shows the cold time to first step and later runs the warm one.
#
# Environment:
#   BIN           folder holding monodist-bench (built with --features cuda)      [dist]
#   TORCH_REF     torch_reference_step.py; skipped when absent                    [$BIN/torch_reference_step.py]
#   TORCH_SIZES   reference runs, WIDTHxHEIGHT:BATCH, space-separated (empty: none) [640x192:12 1024x320:4]
#   RUNS          our runs, WIDTHxHEIGHT:BATCH:METHOD:WARMUP:STEPS[:profile], space-separated;
#                 METHOD may name a variant after a slash (paper/authors: --variant authors)
#                 and an encoder after an at sign, with the HR decoder (baseline@mpvit-small)
#                 (":profile" writes a per-kernel time table)  [640x192:12:baseline:3:20 1024x320:4:baseline:3:20]
#                 "|" splits them into lanes that run at the same time, each in order, sharing
#                 the kernel cache: a cold cache tunes sooner so (the compiler runs on the CPU),
#                 but the lanes disturb each other's timings, so measure with one lane
#   KERNEL_CACHE  kernel cache folder; KERNEL_CACHE_TAR (space-separated .tar.gz files, or the
#                 prefixes of their parts PREFIX.00, PREFIX.01, ...), where they exist, are
#                 unpacked into it first [deploy/kernel-cache/{autotune,kernels,cudnn}-cache.tar.gz:
#                 the committed caches of the last card, without which a first step tunes,
#                 compiles and searches for minutes; KERNEL_CACHE_TAR= starts cold]. At the end
#                 the autotune results go to OUT/autotune-cache.tar.gz, the compiled kernels to
#                 OUT/kernels-cache.tar.gz and cuDNN's algorithm choices to
#                 OUT/cudnn-cache.tar.gz, each split into parts of 15 MiB when larger (what a
#                 device call brings back per file); PACK=no skips the packing, for a run that
#                 another one follows
#   OUT           where log.txt, the kernel profiles and the cache go                       [.]
#   DEADLINE      seconds this script may take in all; each run gets what is left    [570]
set -u
BIN=${BIN:-dist}
OUT=${OUT:-.}
TORCH_REF=${TORCH_REF:-$BIN/torch_reference_step.py}
TORCH_SIZES=${TORCH_SIZES-640x192:12 1024x320:4}
RUNS=${RUNS-640x192:12:baseline:3:20 1024x320:4:baseline:3:20}
KERNEL_CACHE=${KERNEL_CACHE:-/tmp/monodist-kernel-cache}
DEADLINE=${DEADLINE:-570}
log=$OUT/log.txt
start=$(date +%s)
left() { echo $((DEADLINE - ($(date +%s) - start))); }
say() { echo "$@" | tee -a "$log"; }

mkdir -p "$KERNEL_CACHE" "$OUT"
. "$(dirname "$0")/cudnn-path.sh"
say "$CUDNN_FOUND"
cache_parts="autotune kernels cudnn"
for tarball in ${KERNEL_CACHE_TAR-$(for part in $cache_parts; do echo "$(dirname "$0")/kernel-cache/$part-cache.tar.gz"; done)}; do
  compgen -G "$tarball*" >/dev/null || continue
  if [ -f "$tarball" ]; then cat "$tarball"; else cat "$tarball".[0-9]*; fi |
    tar -xz -C "$KERNEL_CACHE" && say "kernel cache restored from $tarball"
done
pack_cache() {
  local part tarball
  for part in $cache_parts; do
    [ -d "$KERNEL_CACHE/$part" ] || continue
    tarball=$OUT/$part-cache.tar.gz
    tar -czf "$tarball" -C "$KERNEL_CACHE" "$part"
    if [ "$(stat -c %s "$tarball")" -gt $((15 << 20)) ]; then
      split -b 15M -d "$tarball" "$tarball." && rm "$tarball"
    fi
    say "$part cache: $(du -sh "$KERNEL_CACHE/$part" | cut -f1), packed $(du -ch "$tarball"* | tail -1 | cut -f1)"
  done
}
[ "${PACK:-yes}" = no ] || trap pack_cache EXIT
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader | tee -a "$log"

if [ -f "$TORCH_REF" ]; then
  for spec in $TORCH_SIZES; do
    IFS=: read -r size batch <<<"$spec"
    # The reference prints max_memory_allocated; the reserved figure is what compares with
    # our pool.
    timeout $(left) python3 -c "
import runpy, sys, torch
sys.argv = ['torch_reference_step.py'] + sys.argv[1:]
runpy.run_path('$TORCH_REF', run_name='__main__')
print(f'  torch max_memory_reserved {torch.cuda.max_memory_reserved() / 2**30:.2f} GiB')
" --width "${size%x*}" --height "${size#*x}" --batch "$batch" 2>&1 | tail -2 | tee -a "$log"
  done
fi

# One lane: its runs in order, each its own process. Memory is sampled per run only when a
# lane has the GPU to itself.
run_lane() {
  local lane=$1 sample=$2 spec size batch method warmup steps profile budget extra t0 smi
  local run variant
  for spec in $3; do
    IFS=: read -r size batch run warmup steps profile <<<"$spec"
    method=${run%@*} variant=()
    [ "$run" != "$method" ] && variant=(--encoder "${run#*@}" --decoder hr)
    [ "${method%/*}" != "$method" ] && variant+=(--variant "${method#*/}")
    method=${method%/*}
    run=${run//[\/@]/-}
    budget=$(left)
    if [ "$budget" -lt 20 ]; then say "== $spec: skipped, ${budget} s left"; continue; fi
    # A profiled run times each kernel (the file's last table is the last step); the others
    # print the phase split.
    extra=(--profile)
    [ "${profile:-}" = profile ] && extra=(--kernel-profile "$OUT/kernels-$size-$run.txt")
    say "== monodist-bench $size b$batch $method${variant[*]:+ ${variant[*]}}, lane $lane (${budget} s left)"
    [ "$sample" = yes ] && { nvidia-smi --query-gpu=memory.used --format=csv,noheader,nounits \
      -lms 200 >"$OUT/smi.txt" & smi=$!; }
    t0=$(date +%s)
    timeout "$budget" "$BIN/monodist-bench" --backend cuda --kernel-cache "$KERNEL_CACHE" \
      --size "$size" --batch "$batch" --method "$method" "${variant[@]}" --warmup "$warmup" \
      --steps "$steps" --autotune-log "$OUT/autotune-$size-$run-lane$lane.txt" "${extra[@]}" 2>&1 | grep -v '^\s*$' | sed "s/^/[$lane] /" | tee -a "$log"
    if [ "$sample" = yes ]; then
      kill $smi
      say "   [$lane] wall $(( $(date +%s) - t0 )) s, peak nvidia-smi memory.used $(sort -n "$OUT/smi.txt" | tail -1) MiB"
    else
      say "   [$lane] wall $(( $(date +%s) - t0 )) s"
    fi
  done
}

IFS='|' read -ra lanes <<<"$RUNS"
sample=yes
[ "${#lanes[@]}" -gt 1 ] && sample=no
for i in "${!lanes[@]}"; do run_lane "$i" "$sample" "${lanes[$i]}" & done
wait
# A call brings back at most 8 files: a run whose kernels were all cached logged no tuning.
rm -f "$OUT/smi.txt"
find "$OUT" -maxdepth 1 -name 'autotune-*.txt' -empty -delete
