#!/usr/bin/env bash
# The training loss of one synthetic run per --allreduce-dtype (f32, bf16, f16): the same data,
# seed and flags, two local CPU workers, so the gradient's rounding on the wire is the only
# difference. Writes OUT/curves.png (each step's loss, the mean over both workers) and prints
# each run's last-epoch mean loss and weights digest.
#
#   bench/wire-dtype-curves.sh [OUT]        (default: wire-dtype-out)
#
# Environment: EPOCHS [3], STEPS per epoch [12], BIN, a folder of built binaries (default:
# target/release; `cargo build --release -p coordinator -p worker -p monodist` first).
# Finished runs are kept: rerunning redraws.
set -euo pipefail
cd "$(dirname "$0")/.."
out="${1:-wire-dtype-out}"
bin="${BIN:-target/release}"
epochs="${EPOCHS:-3}" steps="${STEPS:-12}"
data="$out/data"
if [ ! -d "$data/splits/synth" ]; then
  "$bin/monodist" synth --out "$data" --seed 7 --drives 2 --frames 30 --width 416 --height 128 \
    --image-format jpg
fi
port=50300
for dtype in f32 bf16 f16; do
  run="$out/$dtype"
  if [ ! -d "$run/checkpoints/epoch-$(printf %04d "$epochs")" ]; then
    rm -rf "$run"
    echo "== --allreduce-dtype $dtype"
    "$bin/coordinator" --spawn-local --backend cpu --workers 2 --listen "127.0.0.1:$port" \
      --data "$data" --split synth --height 64 --width 96 --batch-size 2 --epochs "$epochs" \
      --steps "$steps" --seed 1 --no-validation --allreduce-dtype "$dtype" --out "$run"
  fi
  port=$((port + 1))
done

python3 - "$out" <<'EOF'
import json, pathlib, sys
from PIL import Image, ImageDraw

out = pathlib.Path(sys.argv[1])
colours = {"f32": (0, 0, 0), "bf16": (220, 50, 32), "f16": (0, 90, 181)}
curves = {}
for dtype in colours:
    lines = [json.loads(l) for l in (out / dtype / "metrics.jsonl").read_text().splitlines()]
    steps = [l for l in lines if l.get("kind") == "step"]
    by_step = {}
    for s in steps:
        by_step.setdefault(s["global_step"], []).append(s["losses"]["total"])
    curves[dtype] = [sum(v) / len(v) for _, v in sorted(by_step.items())]
    digests = [l["weights_hash"] for l in lines if l.get("kind") == "epoch"]
    final = max(s["epoch"] for s in steps)
    last = [s["losses"]["total"] for s in steps if s["epoch"] == final]
    print(f"{dtype}: {len(curves[dtype])} steps, last epoch's mean loss "
          f"{sum(last) / max(len(last), 1):.5f}, final weights {digests[-1] if digests else '-'}")

w, h, margin = 900, 420, 60
image = Image.new("RGB", (w, h), "white")
draw = ImageDraw.Draw(image)
values = [v for c in curves.values() for v in c]
lo, hi = min(values), max(values)
n = max(len(c) for c in curves.values())
x = lambda i: margin + (w - 2 * margin) * i / max(n - 1, 1)
y = lambda v: h - margin - (h - 2 * margin) * (v - lo) / max(hi - lo, 1e-12)
draw.rectangle([margin, margin, w - margin, h - margin], outline=(160, 160, 160))
for k in range(5):
    v = lo + (hi - lo) * k / 4
    draw.text((4, y(v) - 6), f"{v:.4f}", fill=(90, 90, 90))
draw.text((w // 2 - 80, h - margin + 20), "global step (mean loss of both workers)", fill=(0, 0, 0))
for row, (dtype, curve) in enumerate(curves.items()):
    draw.line([(x(i), y(v)) for i, v in enumerate(curve)], fill=colours[dtype], width=2)
    draw.text((w - margin - 110, margin + 10 + 16 * row), f"--allreduce-dtype {dtype}", fill=colours[dtype])
image.save(out / "curves.png")
print(f"wrote {out / 'curves.png'}")
EOF
