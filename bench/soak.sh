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
# Per process and quarter of the epochs (from epoch 1, past the start's allocations): the
# median and the largest VmRSS, and the open descriptors' range. A sample during a
# checkpoint holds its blobs, so the largest swings; a leak moves the medians.
quarter=$(((epochs + 3) / 4))
echo "| process | epochs | median VmRSS | largest VmRSS | open fds |"
echo "|---|---|---|---|---|"
for process in coordinator "${!workers[@]}"; do
    [ "$process" = coordinator ] || process=worker-$process
    for q in 0 1 2 3; do
        awk -F, -v p="$process" -v q="$q" -v n="$quarter" \
            'NR > 1 && $3 == p && $2 >= 1 && int(($2 - 1) / n) == q {print $5, $6}' \
            "$folder/soak.csv" | sort -n | awk -v p="$process" -v q="$q" -v n="$quarter" '
            { rss[NR] = $1; if (NR == 1 || $2 < lo) lo = $2; if ($2 > hi) hi = $2 }
            END { if (NR) printf "| %s | %d-%d | %.0f MiB | %.0f MiB | %d-%d |\n", p,
                q * n + 1, (q + 1) * n, rss[int((NR + 1) / 2)] / 1024, rss[NR] / 1024, lo, hi }'
    done
done
exit "$status"
