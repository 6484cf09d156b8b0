#!/usr/bin/env bash
# One GPU, one go: PyTorch's reference step and ours at 640x192 (gpu-bench.sh), two CUDA
# workers sharing the GPU through the real coordinator at the same shapes (so they reuse the
# kernel cache), then ours at 1024x320. What one device call of 10 minutes can hold.
#
# Environment: BIN (folder with monodist-bench, worker, coordinator and monodist, the first two
# built with --features cuda; torch_reference_step.py beside them is run if present), OUT,
# KERNEL_CACHE (and KERNEL_CACHE_TAR to start warm), BENCH_DEADLINE (seconds for the first
# gpu-bench.sh, default 300; 0 skips it, for a call after one that measured those rows),
# TWO_TIMEOUT (seconds for the two workers, default 150), STEPS (their steps, default 15),
# LAST_RUNS (the last gpu-bench.sh's RUNS), TOTAL (seconds for the whole script, default 540).
set -u
here=$(dirname "$0")
BIN=${BIN:?set BIN}
OUT=${OUT:-.}
export KERNEL_CACHE=${KERNEL_CACHE:-/tmp/monodist-kernel-cache}
mkdir -p "$KERNEL_CACHE" "$OUT"
start=$(date +%s)
data=$(mktemp -d)
# The workers' data, rendered while the first bench compiles.
nice -n 19 "$BIN/monodist" synth --out "$data" --seed 3 --drives 3 --frames 160 --width 640 \
  --height 192 --image-format jpg --val-fraction 0.05 --test-fraction 0.05 >"$OUT/synth.log" 2>&1 &
synth=$!
if [ "${BENCH_DEADLINE:-300}" -gt 0 ]; then
  TORCH_SIZES="640x192:12 1024x320:4" RUNS="640x192:12:baseline:2:10" \
    DEADLINE=${BENCH_DEADLINE:-300} BIN=$BIN OUT=$OUT bash "$here/gpu-bench.sh"
else # only KERNEL_CACHE_TAR's unpacking
  TORCH_REF=none RUNS="" PACK=no BIN=$BIN OUT=$OUT bash "$here/gpu-bench.sh"
fi
wait $synth
echo "== two CUDA workers on one GPU ($(( $(date +%s) - start )) s in)" | tee -a "$OUT/log.txt"
t0=$(date +%s)
BIN=$BIN OUT="$data/run" GPUS="0 0" EPOCHS=1 STEPS=${STEPS:-15} DATA="$data" SPLIT=synth PORT=50100 \
  timeout "${TWO_TIMEOUT:-150}" bash "$here/four-gpu.sh" --method baseline --height 192 --width 640 \
  --batch-size 12 >"$OUT/two.log" 2>&1
echo "   rc $? after $(( $(date +%s) - t0 )) s" | tee -a "$OUT/log.txt"
mkdir -p "$OUT/two" && cp -r "$data/run/logs" "$data/run/metrics.jsonl" "$OUT/two/" 2>/dev/null
ls "$data/run/checkpoints" 2>&1 | tee -a "$OUT/log.txt"
TORCH_REF=none RUNS=${LAST_RUNS:-1024x320:4:baseline:2:10 640x192:12:baseline:1:5} \
  DEADLINE=$(( ${TOTAL:-540} - ($(date +%s) - start) )) BIN=$BIN OUT=$OUT bash "$here/gpu-bench.sh"
