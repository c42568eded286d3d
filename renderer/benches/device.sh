#!/usr/bin/env bash
# The renderer benchmark on a machine with a hardware GPU: GPU path and CPU path side by side,
# 128³ and 256³ at 256² and 512², every method, d = 0.5 and 1; prints the tables (and keeps a
# copy under $OUT when that is set). Under 10 minutes end to end on one GPU and 16 cores.
#
#   bash renderer/benches/device.sh            # from the repository root
#
# Where cargo is present it builds the benchmark first (release, about 3 minutes with a warm
# registry). Where it is not (a GPU machine without Rust or without network), it runs the binary
# that `renderer/benches/device.sh --prepare` built here and left in renderer/benches/.device/,
# together with the Vulkan loader's Debian packages it downloaded there (unpacked only when the
# machine has no libvulkan.so.1). That folder is ignored by git; carry it along.
set -euo pipefail
cd "$(dirname "$0")/../.."
dir=renderer/benches/.device
out=${OUT:-}

if [ "${1:-}" = "--prepare" ]; then
  mkdir -p "$dir"
  cargo bench -p renderer --bench render --no-run
  bin=$(ls -t target/release/deps/render-* | grep -v '\.d$' | head -1)
  strip -o "$dir/render" "$bin"
  (cd "$dir" && apt-get download libvulkan1 >/dev/null)
  ls -la "$dir"
  exit 0
fi

if command -v cargo >/dev/null; then
  cargo bench -p renderer --bench render --no-run
  bin=$(ls -t target/release/deps/render-* | grep -v '\.d$' | head -1)
elif [ -x "$dir/render" ]; then
  bin=$dir/render
else
  echo "device.sh: no cargo and no prepared binary in $dir (run 'device.sh --prepare' where cargo is)" >&2
  exit 2
fi

if ! ldconfig -p | grep -q 'libvulkan.so.1'; then
  for f in "$dir"/*.deb; do [ -e "$f" ] && dpkg -x "$f" /; done
  ldconfig
fi
# NVIDIA's ICD where the image keeps it outside the loader's search path.
for icd in /usr/local/nvidia/share/vulkan/icd.d/nvidia_icd.json /usr/share/vulkan/icd.d/nvidia_icd.json; do
  if [ -z "${VK_DRIVER_FILES:-}" ] && [ -e "$icd" ]; then export VK_DRIVER_FILES=$icd; fi
done
export XDG_RUNTIME_DIR=${XDG_RUNTIME_DIR:-/tmp/xdg-runtime-$(id -u)}
mkdir -p "$XDG_RUNTIME_DIR" && chmod 700 "$XDG_RUNTIME_DIR"
export WGPU_DEBUG=0

command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader || true
run() {
  echo "+ $*"
  if [ -n "$out" ]; then "$bin" "$@" 2>&1 | tee -a "$out/device-bench.txt"; else "$bin" "$@" 2>&1; fi
}
# The slow reference path only where it finishes in seconds; the GPU and CPU paths everywhere.
run --backends gpu,cpu,reference --slow 128x256 --sizes 128,256 --viewports 256,512 --d 0.5 --frames 5 --no-extras
run --backends gpu,cpu --sizes 128,256 --viewports 256,512 --d 1.0 --frames 5 --no-extras
