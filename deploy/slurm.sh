#!/bin/bash
# The paper's 1024x320 run on Slurm: one task per GPU, the coordinator on the first node.
#
#   DATA=/path/to/kitti_raw SPLIT=/path/to/eigen_zhou/train_files.txt \
#     PRETRAINED=/path/to/resnet18-f37072fd.pth sbatch deploy/slurm.sh
#
# `coordinator` and `worker` (built with --features cuda) must be on PATH on every node, and
# DATA and PRETRAINED (torchvision's ImageNet ResNet18, from
# https://download.pytorch.org/models/resnet18-f37072fd.pth) readable from every node. A requeued job resumes from its newest checkpoint.
#SBATCH --job-name=monodist
#SBATCH --nodes=1
#SBATCH --ntasks=4
#SBATCH --gpus-per-task=1
#SBATCH --cpus-per-task=8
#SBATCH --time=48:00:00
#SBATCH --requeue
set -euo pipefail

: "${DATA:?set DATA to the KITTI raw root}"
: "${SPLIT:?set SPLIT to the training split file}"
: "${PRETRAINED:?set PRETRAINED to the torchvision file resnet18-f37072fd.pth}"
OUT=${OUT:-$PWD/runs/monodist-$SLURM_JOB_ID}
HEAD=$(scontrol show hostnames "$SLURM_JOB_NODELIST" | head -n 1)
PORT=${PORT:-50051}
TOKEN_FILE=$OUT/token
mkdir -p "$OUT"
[ -s "$TOKEN_FILE" ] || (umask 077 && head -c 16 /dev/urandom | od -An -tx1 | tr -d ' \n' > "$TOKEN_FILE")

if compgen -G "$OUT/checkpoints/epoch-*" > /dev/null; then
    RUN=(--resume)
else
    RUN=(--preset paper-1024x320-4gpu --data "$DATA" --split "$SPLIT" --pretrained "$PRETRAINED")
fi
coordinator "${RUN[@]}" --workers "$SLURM_NTASKS" --out "$OUT" \
    --listen "0.0.0.0:$PORT" --token-file "$TOKEN_FILE" &
COORDINATOR=$!

# Each task sees its own GPU as device 0; tasks sharing a node listen on distinct ports.
srun --kill-on-bad-exit=1 bash -c \
    'exec worker --coordinator "http://'"$HEAD:$PORT"'" --backend cuda --device 0 \
        --listen "0.0.0.0:$((50052 + SLURM_LOCALID))" --token-file "'"$TOKEN_FILE"'"'
wait "$COORDINATOR"
