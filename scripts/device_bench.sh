#!/usr/bin/env bash
# The GPU path on a machine with a real GPU (issue 5): checks parity with the CPU on that GPU
# (tests/gpu.rs: the estimators; tests/gpu_kernels.rs: the grid build and PCA normals) and times the paper table (10k..300k points) and horizon and raycast bakes on
# --device gpu and --device cpu. Everything it prints is also written under ${OUT:-bench-out}/.
#
# The device machine reaches no registry, so the binaries are built here first:
#   bash scripts/device_bench.sh build   # here: release aobake and the GPU tests, stripped, into
#                                        # target/device-bench/ (carry that path to the device)
#   bash scripts/device_bench.sh run     # there: needs only the GPU's Vulkan driver
# `run` without target/device-bench/ builds with cargo (for a machine that has the crates).
set -euo pipefail
cd "$(dirname "$0")/.."
mode="${1:-run}"
bin=target/device-bench
export CARGO_TERM_COLOR=never

if [ "$mode" = build ] || [ ! -x "$bin/aobake" ]; then
  echo "== build (release)"
  cargo build --release --bin aobake 2>&1 | tail -1
  mkdir -p "$bin"
  for t in gpu gpu_kernels; do
    test_bin=$(cargo test --release --test "$t" --no-run --message-format=json 2>/dev/null \
      | grep '"kind":\["test"\]' | grep "\"name\":\"$t\"" \
      | sed -n 's/.*"executable":"\([^"]*\)".*/\1/p' | tail -1)
    [ -n "$test_bin" ] || { echo "no test binary for tests/$t.rs"; exit 1; }
    cp "$test_bin" "$bin/$t-tests"
    strip "$bin/$t-tests" 2>/dev/null || true
  done
  cp target/release/aobake "$bin/aobake"
  strip "$bin/aobake" 2>/dev/null || true
  du -sh "$bin"
  [ "$mode" = build ] && exit 0
fi

out="${OUT:-bench-out}"
mkdir -p "$out"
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

echo "== parity on this GPU (tests/gpu.rs, tests/gpu_kernels.rs)"
# From the checkout's root: the tests find assets/ and shaders/ relative to it.
: > "$out/parity.txt"
for t in gpu gpu_kernels; do
  AOBAKE_BIN="$bin/aobake" "$bin/$t-tests" --nocapture --test-threads=1 2>&1 | tee -a "$out/parity.txt" \
    | grep -E 'test result|outside the tolerance|differ|within|flipped|point the same way|skipping|panicked|FAILED' || true
done
[ "$(grep -c 'test result: ok' "$out/parity.txt")" -eq 2 ] || { echo "parity tests failed: see $out/parity.txt"; exit 1; }
if grep -q 'skipping' "$out/parity.txt"; then
  echo "no adapter was found: the GPU numbers below would be the CPU's"; exit 1
fi

echo "== grid build and PCA normals (aobake bench normals)"
"$bin/aobake" bench normals --sizes 10000,50000,100000,300000,1000000 --runs 5 2>&1 | tee "$out/normals.md"

for device in gpu cpu; do
  echo "== paper table, --device $device"
  "$bin/aobake" bench paper-table --device "$device" --sizes 10000,50000,100000,300000 --runs 7 \
    2>&1 | tee "$out/paper-table-$device.md"
done

echo "== horizon and raycast: ao stage of one bake of the bunny"
for method in horizon raycast; do
  for n in 100000 300000; do
    for device in gpu cpu; do
      "$bin/aobake" bake assets/bunny.ply -o "$out/$method-$n-$device.glb" \
        --method "$method" --points "$n" --device "$device" --report "$out/$method-$n-$device.json"
      if command -v python3 >/dev/null; then
        python3 - "$out/$method-$n-$device.json" "$method" "$n" <<'PY' | tee -a "$out/methods.md"
import json, sys
r = json.load(open(sys.argv[1]))
ao = next(s for s in r["stages"] if s["name"] == "ao")
extra = {k: round(v, 4) for k, v in ao.items() if k.endswith("_seconds")}
print(f"| {sys.argv[2]} | {sys.argv[3]} | {r['device']} | {ao['seconds'] * 1e3:.1f} ms | {extra} | {ao.get('fallback', '')} |")
PY
      else
        cat "$out/$method-$n-$device.json"
      fi
      rm -f "$out/$method-$n-$device.glb"
    done
  done
done
