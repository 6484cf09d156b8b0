#!/usr/bin/env bash
# Builds what a GPU device call runs and packs it into dist/ (gzipped: a call carries at most
# 64 MiB and the machine has no Rust). On the device machine, deploy/unpack-gpu.sh turns dist/
# back into runnable files.
#
# Environment:
#   BINS     the binaries, built with CUDA        [monodist-bench monodist worker coordinator]
#   TESTS    model's test targets to build with CUDA and pack as <name>-cuda, e.g. "cudnn
#            golden" (cudnn: the convolution passes against CubeCL and the CPU) [none]
#   GOLDEN   golden files packed with the golden test, from ../shared/golden: "small" (the
#            layer and loss tensors, 6 MB) or "all" (with the 32 MB of Monodepth2 weights the
#            network test needs)                                                    [small]
#   PROBE    yes: PyTorch's kernel-class profile and the convolution probe too      [no]
# PyTorch's reference step is always packed when ../shared has it.
set -euo pipefail
cd "$(dirname "$0")/.."
shared=${MONODIST_SHARED:-../shared}
target=${CARGO_TARGET_DIR:-target}
BINS=${BINS:-monodist-bench monodist worker coordinator}
TESTS=${TESTS:-}
# One feature resolution for the binaries and the tests, so that neither rebuilds the other's
# dependencies.
packages=(-p monodist -p worker -p coordinator -p model)
features=monodist/cuda,worker/cuda,model/cuda
# shellcheck disable=SC2046 # one --bin per name
cargo build --release "${packages[@]}" --features "$features" $(printf -- '--bin %s ' $BINS)
rm -rf dist && mkdir -p dist
for bin in $BINS; do
  gzip -c "$target/release/$bin" >"dist/$bin.gz"
done
for name in $TESTS; do
  # The test binary's path is the last line cargo prints for it (tests/NAME.rs, or
  # tests/NAME/main.rs for a test of several files).
  test_bin=$(cargo test --release "${packages[@]}" --features "$features" --test "$name" \
    --no-run 2>&1 | sed -n "s/.*Executable tests\/$name\(\.rs\|\/main\.rs\) (\(.*\))$/\2/p" |
    tail -1)
  [ -n "$test_bin" ] || { echo "pack-gpu: test $name did not build" >&2; exit 1; }
  gzip -c "$test_bin" >"dist/$name-cuda.gz"
done
[ -f "$shared/bench/torch_reference_step.py" ] && cp "$shared/bench/torch_reference_step.py" dist/
if [ "${PROBE:-no}" = yes ]; then
  [ -f "$shared/bench/torch_profile_step.py" ] && cp "$shared/bench/torch_profile_step.py" dist/
  # The convolution probe (deploy/gpu-probe.sh), with the autotune cache its CubeCL runs start from.
  if [ -d "$shared/gpu/convprobe/bin" ]; then
    cp -r "$shared/gpu/convprobe/bin" dist/convprobe && chmod -R u+w dist/convprobe
    cp deploy/kernel-cache/autotune-cache.tar.gz dist/convprobe/
  fi
fi
if [[ " $TESTS " == *" golden "* ]]; then
  mkdir -p dist/golden
  cp "$shared"/golden/md2_golden.safetensors "$shared"/golden/mvc_golden.safetensors dist/golden/
  [ "${GOLDEN:-small}" = all ] && cp "$shared"/golden/md2_resnet18_weights.*.safetensors dist/golden/
fi
chmod -R u+w dist
du -ch dist/* | tail -1
