#!/usr/bin/env bash
# Times `monodist-bench --backend cuda` beside PyTorch's reference Monodepth2 step on one GPU,
# in one go, so that both figures come from the same card. Each run is its own process (a
# memory pool keeps what earlier runs allocated) and all share one kernel cache, so the first
# run of a shape shows the cold time to first step and later runs the warm one.
#
# Environment:
#   BIN           folder holding monodist-bench (built with --features cuda)      [dist]
#   TORCH_REF     torch_reference_step.py; skipped when absent                    [$BIN/torch_reference_step.py]
#   TORCH_SIZES   reference runs, WIDTHxHEIGHT:BATCH, space-separated   [640x192:12 1024x320:4]
#   RUNS          our runs, WIDTHxHEIGHT:BATCH:METHOD:WARMUP:STEPS[:profile], space-separated
#                 (":profile" writes a per-kernel time table)  [640x192:12:baseline:3:20 1024x320:4:baseline:3:20]
#   KERNEL_CACHE  kernel cache folder; KERNEL_CACHE_TAR (a .tar.gz), when it exists, is unpacked
#                 into it first, and the cache is packed into OUT/kernel-cache.tar.gz at the end
#                 (gzipped: a tuned cache is tens of MB)
#   OUT           where log.txt, the kernel profiles and the cache go                       [.]
#   DEADLINE      seconds this script may take in all; each run gets what is left    [570]
set -u
BIN=${BIN:-dist}
OUT=${OUT:-.}
TORCH_REF=${TORCH_REF:-$BIN/torch_reference_step.py}
TORCH_SIZES=${TORCH_SIZES:-640x192:12 1024x320:4}
RUNS=${RUNS:-640x192:12:baseline:3:20 1024x320:4:baseline:3:20}
KERNEL_CACHE=${KERNEL_CACHE:-/tmp/monodist-kernel-cache}
DEADLINE=${DEADLINE:-570}
log=$OUT/log.txt
start=$(date +%s)
left() { echo $((DEADLINE - ($(date +%s) - start))); }
say() { echo "$@" | tee -a "$log"; }

mkdir -p "$KERNEL_CACHE"
if [ -n "${KERNEL_CACHE_TAR:-}" ] && [ -f "$KERNEL_CACHE_TAR" ]; then
  tar -xzf "$KERNEL_CACHE_TAR" -C "$KERNEL_CACHE" && say "kernel cache restored from $KERNEL_CACHE_TAR"
fi
trap 'tar -czf "$OUT/kernel-cache.tar.gz" -C "$KERNEL_CACHE" . ; say "kernel cache: $(du -sh "$KERNEL_CACHE" | cut -f1)"' EXIT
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

for spec in $RUNS; do
  IFS=: read -r size batch method warmup steps profile <<<"$spec"
  budget=$(left)
  if [ "$budget" -lt 20 ]; then say "== $spec: skipped, ${budget} s left"; continue; fi
  # A profiled run times each kernel (the file's last table is the last step); the others
  # print the phase split.
  extra=(--profile)
  [ "${profile:-}" = profile ] && extra=(--kernel-profile "$OUT/kernels-$size-$method.txt")
  say "== monodist-bench $size b$batch $method (${budget} s left)"
  nvidia-smi --query-gpu=memory.used --format=csv,noheader,nounits -lms 200 >"$OUT/smi.txt" &
  smi=$!
  t0=$(date +%s)
  timeout "$budget" "$BIN/monodist-bench" --backend cuda --kernel-cache "$KERNEL_CACHE" \
    --size "$size" --batch "$batch" --method "$method" --warmup "$warmup" --steps "$steps" \
    "${extra[@]}" 2>&1 | grep -v '^\s*$' | tee -a "$log"
  kill $smi
  say "   wall $(( $(date +%s) - t0 )) s, peak nvidia-smi memory.used $(sort -n "$OUT/smi.txt" | tail -1) MiB"
done
rm -f "$OUT/smi.txt"
