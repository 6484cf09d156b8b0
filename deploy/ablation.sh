#!/usr/bin/env bash
# The paper's ablation (its Table II) on synthetic KITTI-format data: every row trains on the
# same data with the same budget through the real coordinator and two local workers, then is
# evaluated on the synthetic test split with the Eigen protocol. Rows in the paper's order:
#   components  Baseline, +DA, +SRD, +SRD+DA, full (+MVC): ENCODER with the HR decoder in
#               every row, DA switched by --offset-refinement;
#   masks       the full method with each distillation mask (w/o = +SRD+DA, hard = full);
#   backbones   Baseline and Ours for ResNet18, ResNet50, Swin-T and MPViT-S, HR decoder.
#
#   deploy/ablation.sh [OUT]            (defaults: OUT=ablation-out)
#
# Sizes come from the environment: HEIGHT, WIDTH, BATCH (per worker), EPOCHS, STEPS (per
# epoch), BACKEND, ENCODER (the first two blocks' encoder, default mpvit-small as the paper;
# resnet18 is the quick one); BIN names a folder of built binaries (default: build them into
# target/release); ONLY, a regular expression, runs the rows whose names match.
# Finished rows are kept: rerunning resumes. The table goes to OUT/ablation.md.
set -euo pipefail
cd "$(dirname "$0")/.."
out="${1:-ablation-out}"
height="${HEIGHT:-64}" width="${WIDTH:-192}" batch="${BATCH:-2}"
epochs="${EPOCHS:-3}" steps="${STEPS:-20}" backend="${BACKEND:-cpu}"

if [ -z "${BIN:-}" ]; then
  # The workspace's default members, as `cargo test --release` resolves them: nothing rebuilds
  # after the tests (naming packages would resolve other features and rebuild burn).
  cargo build --release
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

# name | flags on top of the common ones: "=name" repeats another row's figures. A run is
# filed by its flags, so rows of equal flags train once.
encoder="${ENCODER:-mpvit-small}"
hr="--decoder hr --encoder $encoder"
variants=(
  "Baseline|--method baseline $hr"
  "Baseline+DA|--method baseline $hr --offset-refinement on"
  "Baseline+SRD|--method paper $hr --offset-refinement off --mask none"
  "Baseline+SRD+DA|--method paper $hr --mask none"
  "Baseline+SRD+DA+MVC (full)|--method paper $hr"
  "Ours (w/o mask)|=Baseline+SRD+DA"
  "Ours (w/auto mask)|--method paper $hr --mask auto"
  "Ours (w/self-discovered mask)|--method paper $hr --mask self-discovered"
  "Ours (w/soft mask)|--method paper $hr --mask soft"
  "Ours (w/hard mask)|=Baseline+SRD+DA+MVC (full)"
)
for backbone in resnet18 resnet50 swin-tiny mpvit-small; do
  variants+=("Baseline ($backbone)|--method baseline --decoder hr --encoder $backbone"
    "Ours ($backbone)|--method paper --decoder hr --encoder $backbone")
done
run_dir() { echo "$out/runs/$(echo "$1" | tr -c 'A-Za-z0-9\n' '_')"; }
port=50100
selected=()
for entry in "${variants[@]}"; do
  name="${entry%%|*}" flags="${entry#*|}"
  [[ "$name" =~ ${ONLY:-.} ]] || continue
  selected+=("$entry")
  [[ "$flags" == =* ]] && continue
  [[ "$flags" == *--seed* ]] || flags="$flags --seed 1"
  run=$(run_dir "$flags")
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
rows = [entry.split("|", 1) for entry in variants]
flags_of = dict(rows)
for name, flags in rows:
    if flags.startswith("="):
        flags = flags_of[flags[1:]]
    if "--seed" not in flags:
        flags += " --seed 1"
    run = out / "runs" / re.sub(r"[^A-Za-z0-9\n]", "_", flags)
    if not (run / "eval.json").exists():
        lines.append(f"| {name} | " + " | ".join(["not run"] + [""] * (len(header) - 1)) + " |")
        continue
    metrics = json.loads((run / "eval.json").read_text())["metrics"]
    # Compute time per step (forward, backward, optimiser; no data, no all-reduce), over both
    # workers: epoch 1 has no teacher yet, later epochs run it.
    steps = [json.loads(l) for l in (run / "metrics.jsonl").read_text().splitlines()]
    steps = [s for s in steps if s.get("kind") == "step"]
    def mean_ms(keep):
        times = [s["compute_seconds"] for s in steps if keep(s["epoch"])]
        return f"{1000 * sum(times) / len(times):.0f}" if times else "-"
    # metrics.jsonl counts epochs from 1.
    cost = [mean_ms(lambda e: e == 1), mean_ms(lambda e: e > 1)]
    lines.append(f"| {name} | " + " | ".join([f"{metrics[n]:.4f}" for n in names] + cost) + " |")
table = "\n".join(lines)
(out / "ablation.md").write_text(table + "\n")
print(table)
EOF
