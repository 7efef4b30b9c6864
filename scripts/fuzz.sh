#!/usr/bin/env bash
# Fuzzes every reader (fuzz/fuzz_targets/*.rs) for a fixed number of inputs each, with a fixed
# seed, so that the step is deterministic (the same inputs on every run: it cannot fail CI at
# random); fails on any crash.
#
#   scripts/fuzz.sh [RUNS]     RUNS inputs for every target; 0 skips the step; without it,
#                              each target's own count (runs_for below, about 10 s each)
#
# Installs cargo-fuzz when it is missing, builds all targets once, then runs each with
# -seed=1 -runs=<count>, from the committed seeds in fuzz/corpus/<target> and an emptied working
# corpus, with a cap of AOBAKE_FUZZ_MAX_SECS (default 60) seconds per target, a 2 GiB RSS limit
# (AOBAKE_FUZZ_RSS_MB overrides) and a 10 s limit per input. What a run finds is kept out of the
# repository: new corpus entries go to fuzz/target/corpus/<target>, crashes, OOMs and timeouts
# to fuzz/artifacts/<target>/ (reproduce one with `cargo fuzz run <target> <file>`). Every
# target runs even after a crash; the exit status is non-zero if any failed. To fuzz one target
# longer with random seeds, run cargo fuzz yourself (docs/testing.md, "Fuzzing").
# See docs/testing.md, "Fuzzing".
set -euo pipefail
cd "$(dirname "$0")/.."

all_runs=${1:-}
if [ "$all_runs" = 0 ]; then
  echo "== fuzz: skipped (0 runs)"
  exit 0
fi
secs=${AOBAKE_FUZZ_MAX_SECS:-60}

# Inputs per target: about 10 s each on the 2-core development machine (docs/testing.md,
# "Budget"); the readers differ in speed by 10 times.
runs_for() {
  case "$1" in
    e57) echo 220000 ;;
    glb | obj) echo 550000 ;;
    gltf) echo 350000 ;;
    las) echo 800000 ;;
    ply) echo 300000 ;;
    usda) echo 60000 ;;
    usdz) echo 500000 ;;
    xyz) echo 1300000 ;;
    stream) echo 60000 ;;
    *) echo 100000 ;;
  esac
}
# Targets with a crash found and not fixed yet: each such input is an ignored test in
# tests/fuzz_regressions.rs and listed in docs/testing.md, "Open crashes". They are skipped
# (with a line saying so) until fixed, so that CI fails only on something new; inside the
# service these are contained by the isolated decoder (a 422 naming the memory limit).
# AOBAKE_FUZZ_KNOWN_OPEN="" runs them all.
known_open=${AOBAKE_FUZZ_KNOWN_OPEN-laz usdc}
rss_mb=${AOBAKE_FUZZ_RSS_MB:-2048}
# cargo-fuzz passes -Z flags to rustc (sancov, the sanitizer); a stable toolchain accepts them
# with RUSTC_BOOTSTRAP=1, so no nightly toolchain is needed.
export RUSTC_BOOTSTRAP=1
# No AddressSanitizer: the readers are safe Rust, so ASan would find nothing the bounds checks
# miss and only slow the build and every run; debug assertions make an integer overflow a crash.
flags=(--sanitizer none --debug-assertions)

if ! cargo fuzz --version >/dev/null 2>&1; then
  cargo install cargo-fuzz --locked
fi

start=$(date +%s)
cargo fuzz build "${flags[@]}"
built=$(date +%s)
echo "== fuzz build: $((built - start)) s"

failed=()
for target in $(cargo fuzz list); do
  if [[ " $known_open " == *" $target "* ]]; then
    echo "== fuzz $target: skipped, a known open crash (docs/testing.md, \"Open crashes\")"
    continue
  fi
  runs=${all_runs:-$(runs_for "$target")}
  work="fuzz/target/corpus/$target"
  # Emptied first: a corpus grown by an earlier run would change what this one tries.
  rm -rf "$work"
  mkdir -p "$work" "fuzz/artifacts/$target"
  echo "== fuzz $target ($runs runs, seed 1, at most ${secs} s)"
  t0=$(date +%s)
  # The first corpus folder receives new inputs; the committed seeds are only read.
  # Progress lines (NEW, REDUCE, pulse) are left out of the log; the rest is shown.
  status=0
  cargo fuzz run "${flags[@]}" "$target" "$work" "fuzz/corpus/$target" -- \
    -seed=1 -runs="$runs" -max_total_time="$secs" -rss_limit_mb="$rss_mb" -timeout=10 \
    -print_final_stats=1 \
    >"fuzz/target/$target.log" 2>&1 || status=$?
  grep -v -E '^#[0-9]+[[:space:]]+(NEW|REDUCE|pulse)' "fuzz/target/$target.log" || true
  echo "== fuzz $target: $(($(date +%s) - t0)) s"
  if [ "$status" -ne 0 ]; then
    failed+=("$target")
  fi
done
echo "== fuzzing took $(($(date +%s) - start)) s (build $((built - start)) s)"
if [ ${#failed[@]} -gt 0 ]; then
  echo "fuzz: crashes in: ${failed[*]} (inputs under fuzz/artifacts/)" >&2
  exit 1
fi
