#!/usr/bin/env bash
# Soak: one run of many one-step epochs at a tiny size (the demo dataset, 64x64, two local
# CPU workers), sampling every few seconds the resident memory (VmRSS) and the open file
# descriptors of the coordinator and of each worker. Memory or descriptors that grow with
# the epochs (a checkpoint, a teacher broadcast, a connection a step) show as a slope.
#
#   bench/soak.sh [EPOCHS (300)] [SECONDS BETWEEN SAMPLES (5)] [FOLDER (/tmp/monodist-soak)]
#
# Builds nothing: it runs target/release/coordinator (or $BIN/coordinator), which starts the
# worker beside it. Writes FOLDER/soak.csv (seconds, epochs done, process, pid, VmRSS KiB,
# open fds) and prints, per process, its figures after the first epoch and at the end.
set -euo pipefail

epochs=${1:-300}
interval=${2:-5}
folder=${3:-/tmp/monodist-soak}
bin=${BIN:-target/release}

rm -rf "$folder"
mkdir -p "$folder"
# --keep-last 2: the disk holds two checkpoints, not one an epoch.
RAYON_NUM_THREADS=1 "$bin/coordinator" --spawn-local --workers 2 --height 64 --width 64 \
    --batch-size 1 --steps 1 --epochs "$epochs" --keep-last 2 --no-tensorboard \
    --out "$folder/run" 2>"$folder/coordinator.log" &
coordinator=$!

# The workers' pids, as the coordinator logs them when it starts them.
workers=()
for _ in $(seq 600); do
    mapfile -t workers < <(sed -n 's/.*started local worker [0-9]* (pid \([0-9]*\)).*/\1/p' \
        "$folder/coordinator.log")
    [ "${#workers[@]}" -ge 2 ] && break
    sleep 0.1
done

# One CSV line for process NAME with pid PID, if it still runs.
sample() {
    local name=$1 pid=$2 rss fds
    rss=$(awk '/^VmRSS:/ {print $2}' "/proc/$pid/status" 2>/dev/null) || return 0
    fds=$(ls "/proc/$pid/fd" 2>/dev/null | wc -l)
    echo "$now,$done,$name,$pid,$rss,$fds" >>"$folder/soak.csv"
}

echo "seconds,epochs_done,process,pid,vmrss_kib,fds" >"$folder/soak.csv"
start=$(date +%s)
while kill -0 "$coordinator" 2>/dev/null; do
    now=$(($(date +%s) - start))
    done=$(grep -c '"kind":"epoch"' "$folder/run/metrics.jsonl" 2>/dev/null || true)
    sample coordinator "$coordinator"
    for i in "${!workers[@]}"; do
        sample "worker-$i" "${workers[$i]}"
    done
    sleep "$interval"
done
status=0
wait "$coordinator" || status=$?

echo "exit status $status after $(($(date +%s) - start)) s; samples in $folder/soak.csv"
# Per process: the first sample after epoch 1 (past the start's allocations), the last, and
# the largest.
echo "| process | after epoch 1 | at the end | largest |"
echo "|---|---|---|---|"
awk -F, 'NR > 1 && $2 >= 1 {
    if (!($3 in first)) { first[$3] = $5 " KiB, " $6 " fds at epoch " $2 }
    last[$3] = $5 " KiB, " $6 " fds at epoch " $2
    if ($5 > max[$3]) max[$3] = $5
    if ($6 > maxfd[$3]) maxfd[$3] = $6
} END {
    for (p in first) print "| " p " | " first[p] " | " last[p] " | " max[p] " KiB, " maxfd[p] " fds |"
}' "$folder/soak.csv" | sort
exit "$status"
