#!/usr/bin/env bash
# Builds what a GPU device call runs and packs it into dist/ (gzipped: a call carries at most
# 64 MiB and the machine has no Rust): monodist-bench, monodist, worker and coordinator with
# CUDA; PyTorch's reference step, its kernel-class profile and the convolution probe when
# ../shared has them; with GOLDEN=yes the CUDA golden test binary and the golden tensors it
# reads. On the device machine, deploy/unpack-gpu.sh
# turns dist/ back into runnable files.
set -euo pipefail
cd "$(dirname "$0")/.."
shared=${MONODIST_SHARED:-../shared}
cargo build --release -p monodist -p worker -p coordinator \
  --features monodist/cuda,worker/cuda --bins
rm -rf dist && mkdir -p dist
for bin in monodist-bench monodist worker coordinator; do
  gzip -c "${CARGO_TARGET_DIR:-target}/release/$bin" >"dist/$bin.gz"
done
for script in torch_reference_step.py torch_profile_step.py; do
  [ -f "$shared/bench/$script" ] && cp "$shared/bench/$script" dist/
done
# The convolution probe (deploy/gpu-probe.sh), with the autotune cache its CubeCL runs start from.
if [ -d "$shared/gpu/convprobe/bin" ]; then
  cp -r "$shared/gpu/convprobe/bin" dist/convprobe && chmod -R u+w dist/convprobe
  cp deploy/kernel-cache/autotune-cache.tar.gz dist/convprobe/
fi
if [ "${GOLDEN:-no}" = yes ]; then
  # The test binary's path is the last line cargo prints for it.
  test_bin=$(cargo test --release -p model --features cuda --test golden --no-run 2>&1 |
    sed -n 's/.*Executable tests\/golden.rs (\(.*\))$/\1/p' | tail -1)
  gzip -c "$test_bin" >dist/golden-cuda.gz
  mkdir -p dist/golden
  cp "$shared"/golden/md2_*.safetensors "$shared"/golden/mvc_golden.safetensors dist/golden/
fi
du -ch dist/* | tail -1
