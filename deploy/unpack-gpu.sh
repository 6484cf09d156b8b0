#!/usr/bin/env bash
# On the device machine: dist/*.gz (from deploy/pack-gpu.sh) into runnable files under $1
# (default /tmp/monodist-bin), with the rest of dist/ beside them. Prints the folder.
set -euo pipefail
bin=${1:-/tmp/monodist-bin}
dist="$(dirname "$0")/../dist"
mkdir -p "$bin"
for packed in "$dist"/*.gz; do
  out="$bin/$(basename "$packed" .gz)"
  gunzip -c "$packed" >"$out" && chmod +x "$out"
done
find "$dist" -mindepth 1 -maxdepth 1 ! -name '*.gz' -exec cp -r {} "$bin/" \;
echo "$bin"
