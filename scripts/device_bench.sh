#!/usr/bin/env bash
# The GPU path on a machine with a real GPU (issue 5): builds, checks parity with the CPU on
# that GPU, and times the paper table (10k..300k points) on --device gpu and --device cpu.
# Everything it prints is also written under ${OUT:-bench-out}/ (the device tool fetches $OUT).
#
#   bash scripts/device_bench.sh            # about 5 minutes on 16 cores, most of it the build
#
# Needs the GPU's Vulkan driver (NVIDIA's ships it) and cargo; nothing is downloaded besides
# the crates of a fresh build.
set -euo pipefail
cd "$(dirname "$0")/.."
out="${OUT:-bench-out}"
mkdir -p "$out"
export CARGO_TERM_COLOR=never
# Vulkan only: the build has no other backend, and a stray lavapipe must not be picked.
export WGPU_BACKEND=vulkan

{
  echo "== machine"
  date -u
  nproc
  grep -m1 'model name' /proc/cpuinfo || true
  command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv || true
  ls /usr/share/vulkan/icd.d/ /etc/vulkan/icd.d/ 2>/dev/null || true
} 2>&1 | tee "$out/machine.txt"

echo "== build (release)"
cargo build --release --bin aobake 2>&1 | tail -3

echo "== parity on this GPU (tests/gpu.rs, release)"
# The tests print the adapter's comparison lines (points outside the tolerance, largest
# difference) with --nocapture.
cargo test --release --test gpu -- --nocapture --test-threads=1 2>&1 | tee "$out/parity.txt" | grep -E 'test result|outside the tolerance|skipping|panicked|FAILED' || true
grep -q 'test result: ok' "$out/parity.txt" || { echo "parity tests failed: see $out/parity.txt"; exit 1; }
if grep -q 'skipping' "$out/parity.txt"; then
  echo "no adapter was found: the GPU numbers below would be the CPU's"; exit 1
fi

for device in gpu cpu; do
  echo "== paper table, --device $device"
  ./target/release/aobake bench paper-table --device "$device" --sizes 10000,50000,100000,300000 --runs 7 \
    2>&1 | tee "$out/paper-table-$device.md"
done
