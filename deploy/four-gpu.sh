#!/usr/bin/env bash
# The paper's headline run on one host with 4 GPUs: the coordinator and 4 CUDA workers, one per
# GPU, with the paper-1024x320-4gpu preset, on synthetic KITTI-size data unless DATA is given.
#
#   deploy/four-gpu.sh                        4 workers, GPUs 0..3
#   GPUS="0 0 0 0" deploy/four-gpu.sh         4 workers sharing GPU 0 (what a 1-GPU host allows)
#   GPUS=0 deploy/four-gpu.sh                 1 worker: the baseline of the scaling figure
#
# The first run on a card autotunes every kernel shape (minutes; see BENCHMARKS.md) and keeps
# the results in KERNEL_CACHE. CubeCL files tuning results per device index, so on one shared
# GPU run GPUS=0 first (one process tunes, undisturbed) and GPUS="0 0 0 0" after; on 4 GPUs
# each worker tunes its own GPU at the same time.
#
# Environment: BIN (folder with coordinator, worker and monodist built with --features cuda;
# default target/release), OUT (run folder), DATA and SPLIT (KITTI raw root and split; default a
# `monodist synth` dataset at 1242x375 in OUT/data of SYNTH_DRIVES drives x SYNTH_FRAMES frames,
# default 4 x 120), EPOCHS, STEPS (per epoch), KERNEL_CACHE (shared by the workers so only the
# first compiles), BACKEND (default cuda; cpu for a smoke test), PRETRAINED (torchvision's
# resnet18-f37072fd.pth, from https://download.pytorch.org/models/: needed with DATA; the
# synthetic run trains from scratch without it), and any extra coordinator flags as arguments.
# A run folder with checkpoints resumes.
set -euo pipefail
. "$(dirname "$0")/cudnn-path.sh"
echo "$CUDNN_FOUND"
bin="${BIN:-target/release}"
out="${OUT:-four-gpu-out}"
gpus=(${GPUS:-0 1 2 3})
cache="${KERNEL_CACHE:-$out/kernel-cache}"
port=${PORT:-50051}
mkdir -p "$out" "$cache"

token="$out/token"
[ -s "$token" ] || (umask 077 && head -c 16 /dev/urandom | od -An -tx1 | tr -d ' \n' > "$token")

if compgen -G "$out/checkpoints/epoch-*" > /dev/null; then
  run=(--resume ${EPOCHS:+--epochs $EPOCHS} ${STEPS:+--steps $STEPS})
else
  weights=()
  [ -z "${PRETRAINED:-}" ] || weights=(--pretrained "$PRETRAINED")
  if [ -z "${DATA:-}" ]; then
    DATA="$out/data"
    [ -d "$DATA/splits/synth" ] || "$bin/monodist" synth --out "$DATA" --seed 3 \
      --drives "${SYNTH_DRIVES:-4}" --frames "${SYNTH_FRAMES:-120}" --image-format jpg
    SPLIT=synth
    [ -n "${PRETRAINED:-}" ] || weights=(--from-scratch)
  fi
  run=(--preset paper-1024x320-4gpu --data "$DATA" --split "${SPLIT:?set SPLIT with DATA}"
    "${weights[@]}" ${EPOCHS:+--epochs $EPOCHS} ${STEPS:+--steps $STEPS})
fi
"$bin/coordinator" "${run[@]}" --workers "${#gpus[@]}" --out "$out" \
  --listen "127.0.0.1:$port" --token-file "$token" "$@" &
coordinator=$!
trap 'kill $coordinator ${workers[*]:-} 2>/dev/null || true' EXIT

workers=()
mkdir -p "$out/logs"
for rank in "${!gpus[@]}"; do
  "$bin/worker" --coordinator "http://127.0.0.1:$port" --backend "${BACKEND:-cuda}" --device "${gpus[$rank]}" \
    --listen "127.0.0.1:$((port + 1 + rank))" --token-file "$token" --kernel-cache "$cache" \
    > "$out/logs/worker-$rank.log" 2>&1 &
  workers+=($!)
done
wait "$coordinator"
