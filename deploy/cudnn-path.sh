#!/usr/bin/env bash
# Sourced by the GPU scripts: puts cuDNN 9 on LD_LIBRARY_PATH, where the CUDA backend's
# `--conv auto` (the default) finds it and runs the convolutions on it. Looks where PyTorch's
# pip package keeps it (site-packages/nvidia/cudnn/lib, whose sibling nvidia/*/lib folders hold
# the cuBLAS and NVRTC its engines open), then where a CUDA installation does; CUDNN_LIB=/path/
# libcudnn.so.9 picks one. Leaves LD_LIBRARY_PATH as it was when none is found (the run then
# says so at start and keeps CubeCL's convolutions). CUDNN_FOUND says what was found, for logs.
cudnn_path() {
  local lib=${CUDNN_LIB:-} root dir
  if [ -z "$lib" ]; then
    for root in /opt/torch/.venv /usr/local/lib/python3*/dist-packages /usr/lib/python3/dist-packages \
      "$HOME"/.local/lib/python3*/site-packages /usr/local/cuda/lib64 /usr/lib/x86_64-linux-gnu /usr/lib64; do
      [ -d "$root" ] || continue
      lib=$(find -L "$root" -maxdepth 8 -name 'libcudnn.so.9*' 2>/dev/null | sort | head -n1)
      [ -n "$lib" ] && break
    done
  fi
  CUDNN_FOUND="cuDNN: none found (set CUDNN_LIB=/path/libcudnn.so.9); CubeCL's convolutions"
  [ -n "$lib" ] && [ -e "$lib" ] || return 0
  dir=$(dirname "$(readlink -f "$lib")")
  local path=$dir
  case "$dir" in
    */nvidia/cudnn/lib) for d in "${dir%/cudnn/lib}"/*/lib; do [ "$d" = "$dir" ] || path="$path:$d"; done ;;
  esac
  export LD_LIBRARY_PATH="$path${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
  CUDNN_FOUND="cuDNN: $lib (LD_LIBRARY_PATH starts with $dir)"
}
cudnn_path
