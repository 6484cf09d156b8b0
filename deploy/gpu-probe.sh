#!/usr/bin/env bash
# One device call with whatever deploy/pack-gpu.sh packed: PyTorch's split by kernel class
# (torch_profile_step.py: default, strict f32, cudnn.benchmark) and every convolution of one
# step on cuDNN and on burn 0.21's CubeCL (../shared/gpu/convprobe) when packed (PROBE=yes),
# our step beside PyTorch's (gpu-bench.sh), then the CUDA tests (cudnn-cuda: the convolution
# passes against CubeCL and the CPU; golden-cuda with the golden tensors), in the time kept
# for them.
#
# Environment: BIN (unpacked dist/, from deploy/unpack-gpu.sh), OUT, PROBE_BUDGET (seconds
# for the convolution probe, default 240), TEST_TIME (seconds for each test binary, default
# 90), RUNS (gpu-bench.sh's, default both sizes of `baseline`), TOTAL (seconds for the whole
# script, default 560).
set -u
here=$(dirname "$0")
BIN=${BIN:?set BIN}
OUT=${OUT:-.}
TOTAL=${TOTAL:-560}
start=$(date +%s)
left() { echo $((TOTAL - ($(date +%s) - start))); }
mkdir -p "$OUT"
log=$OUT/probe.txt
nvidia-smi --query-gpu=name,driver_version,memory.total,clocks.max.sm --format=csv,noheader | tee "$log"

if [ -f "$BIN/torch_profile_step.py" ]; then
  for size in 640x192:12 1024x320:4; do
    IFS=: read -r wh batch <<<"$size"
    echo "== torch_profile_step $wh b$batch ($(left) s left)" | tee -a "$log"
    (cd "$BIN" && timeout 90 python3 torch_profile_step.py --width "${wh%x*}" --height "${wh#*x}" \
      --batch "$batch") 2>&1 | tee -a "$log"
  done
fi

if [ -f "$BIN/convprobe/run-all.sh" ]; then
  echo "== convprobe ($(left) s left)" | tee -a "$log"
  BUDGET=${PROBE_BUDGET:-240} BURN_LIMIT=${BURN_LIMIT:-90} CUDNN_LIMIT=${CUDNN_LIMIT:-50} \
    OUT="$OUT/convprobe" bash "$BIN/convprobe/run-all.sh" >>"$log" 2>&1
  tail -n 40 "$OUT"/convprobe/*.txt 2>/dev/null | grep -E '^==>|TOTAL|PARTIAL' | tee -a "$log"
fi

# What the tests after the bench are kept: each test binary packed, and a margin.
tests_time=15
for t in cudnn-cuda golden-cuda; do [ -x "$BIN/$t" ] && tests_time=$((tests_time + ${TEST_TIME:-90})); done
echo "== gpu-bench.sh ($(left) s left)" | tee -a "$log"
RUNS=${RUNS:-640x192:12:baseline:3:20 1024x320:4:baseline:3:20} \
  DEADLINE=$(( $(left) - tests_time )) BIN=$BIN OUT=$OUT bash "$here/gpu-bench.sh"

# The tests print each comparison; their tails are what the log keeps.
. "$here/cudnn-path.sh"
if [ -x "$BIN/cudnn-cuda" ]; then
  echo "== cuDNN's passes against CubeCL and the CPU ($(left) s left)" | tee -a "$log"
  timeout "${TEST_TIME:-90}" "$BIN/cudnn-cuda" --include-ignored --test-threads 1 --nocapture \
    2>&1 | tail -n 60 | tee -a "$log"
fi
if [ -x "$BIN/golden-cuda" ] && [ -d "$BIN/golden" ]; then
  echo "== golden tests on CUDA ($(left) s left)" | tee -a "$log"
  # Without the network weights (GOLDEN=small) the network test has nothing to read, nor
  # the SRD networks' tests without their file.
  skip=()
  compgen -G "$BIN/golden/md2_resnet18_weights.*" >/dev/null || skip=(--skip networks_match)
  [ -f "$BIN/golden/srd_nets_golden.safetensors" ] ||
    skip+=(--skip hr_decoder --skip mpvit --skip swin)
  [ -f "$BIN/golden/srd_step_golden.safetensors" ] || skip+=(--skip authors_step)
  MONODIST_GOLDEN=$BIN/golden timeout "${TEST_TIME:-90}" "$BIN/golden-cuda" --include-ignored \
    --test-threads 1 --nocapture "${skip[@]}" 2>&1 | tail -n 60 | tee -a "$log"
fi

echo "== done in $(( $(date +%s) - start )) s" | tee -a "$log"

# A call brings back at most 8 files: the two logs and the caches stay (without the compiled
# kernels, a first step compiles for minutes), the rest goes into one archive.
(cd "$OUT" && find . -mindepth 1 -maxdepth 1 ! -name probe.txt ! -name log.txt \
  ! -name '*-cache.tar.gz*' ! -name rest.tar.gz -print0 | tar -czf rest.tar.gz --null -T - --remove-files)
ls -la "$OUT"
