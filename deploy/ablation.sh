#!/usr/bin/env bash
# The paper's ablation (its Tables 2 and 3) on synthetic KITTI-format data: every variant
# trains on the same data with the same budget through the real coordinator and two local
# workers, then is evaluated on the synthetic test split with the Eigen protocol.
#
#   deploy/ablation.sh [OUT]            (defaults: OUT=ablation-out)
#
# Sizes come from the environment: HEIGHT, WIDTH, BATCH (per worker), EPOCHS, STEPS (per
# epoch), BACKEND; BIN names a folder of built binaries (default: build them into
# target/release); ONLY, a regular expression, runs the variants whose names match.
# Finished variants are kept: rerunning resumes. The table goes to OUT/ablation.md.
set -euo pipefail
cd "$(dirname "$0")/.."
out="${1:-ablation-out}"
height="${HEIGHT:-64}" width="${WIDTH:-192}" batch="${BATCH:-2}"
epochs="${EPOCHS:-3}" steps="${STEPS:-20}" backend="${BACKEND:-cpu}"

if [ -z "${BIN:-}" ]; then
  cargo build --release -p coordinator -p worker -p monodist --bin coordinator --bin worker --bin monodist
fi
bin="${BIN:-target/release}"
data="$out/data"
if [ ! -d "$data/splits/synth" ]; then
  "$bin/monodist" synth --out "$data" --seed 7 --drives 3 --frames 40 --width 416 --height 128 \
    --image-format jpg
fi
test_split="$data/splits/synth/test_files.txt"
[ -f "$out/gt_depths.npz" ] || "$bin/monodist" export-gt --data-path "$data" \
  --split-file "$test_split" --velodyne-depth camera-z --out "$out/gt_depths.npz"

# name | flags on top of the common ones
variants=(
  "baseline|--method baseline"
  "+DA|--method baseline --offset-refinement on"
  "+SRD|--method paper --offset-refinement off --mask none"
  "+SRD+MVC|--method paper --offset-refinement off"
  "+SRD+DA|--method paper --mask none"
  "full (SRD+MVC+DA, hard mask)|--method paper"
  "full, soft mask|--method paper --mask soft"
  "full, seed 2|--method paper --seed 2"
)
port=50100
selected=()
for entry in "${variants[@]}"; do
  name="${entry%%|*}" flags="${entry#*|}"
  [[ "$name" =~ ${ONLY:-.} ]] || continue
  selected+=("$entry")
  [[ "$flags" == *--seed* ]] || flags="$flags --seed 1"
  run="$out/runs/$(echo "$name" | tr -c 'A-Za-z0-9\n' '_')"
  if [ ! -f "$run/eval.json" ]; then
    echo "== $name: $flags"
    # shellcheck disable=SC2086
    "$bin/coordinator" --spawn-local --backend "$backend" --workers 2 --listen "127.0.0.1:$port" \
      --data "$data" --split synth --height "$height" --width "$width" --batch-size "$batch" \
      --epochs "$epochs" --steps "$steps" --out "$run" $flags
    checkpoint=$(ls -d "$run"/checkpoints/epoch-* | sort | tail -1)
    "$bin/monodist" evaluate --weights "$checkpoint" --data-path "$data" \
      --split-file "$test_split" --gt "$out/gt_depths.npz" --out "$run/eval.json"
  fi
  port=$((port + 1))
done

python3 - "$out" "${selected[@]}" <<'EOF'
import json, re, sys, pathlib
out, variants = pathlib.Path(sys.argv[1]), sys.argv[2:]
names = ["abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3"]
header = names + ["compute ms/step, epoch 1", "epochs 2+"]
lines = ["| variant | " + " | ".join(header) + " |", "|---" * (len(header) + 1) + "|"]
for entry in variants:
    name = entry.split("|")[0]
    run = out / "runs" / re.sub(r"[^A-Za-z0-9\n]", "_", name)
    metrics = json.loads((run / "eval.json").read_text())["metrics"]
    # Compute time per step (forward, backward, optimiser; no data, no all-reduce), over both
    # workers: epoch 1 has no teacher yet, later epochs run it.
    steps = [json.loads(l) for l in (run / "metrics.jsonl").read_text().splitlines()]
    steps = [s for s in steps if s.get("kind") == "step"]
    def mean_ms(keep):
        times = [s["compute_seconds"] for s in steps if keep(s["epoch"])]
        return f"{1000 * sum(times) / len(times):.0f}" if times else "-"
    cost = [mean_ms(lambda e: e == 0), mean_ms(lambda e: e > 0)]
    lines.append(f"| {name} | " + " | ".join([f"{metrics[n]:.4f}" for n in names] + cost) + " |")
table = "\n".join(lines)
(out / "ablation.md").write_text(table + "\n")
print(table)
EOF
