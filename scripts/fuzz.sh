#!/usr/bin/env bash
# Fuzzes every reader (fuzz/fuzz_targets/*.rs) for a fixed time each; fails on any crash.
#
#   scripts/fuzz.sh [SECONDS]      SECONDS per target, default 20; 0 skips the step
#
# Installs cargo-fuzz when it is missing, builds all targets once, then runs each for SECONDS
# with a 2 GiB RSS limit (AOBAKE_FUZZ_RSS_MB overrides) and a 10 s limit per input, starting
# from the committed seeds in fuzz/corpus/<target>. What a run finds is kept out of the
# repository: new corpus entries go to fuzz/target/corpus/<target>, crashes, OOMs and timeouts
# to fuzz/artifacts/<target>/ (reproduce one with `cargo fuzz run <target> <file>`). Every
# target runs even after a crash; the exit status is non-zero if any failed.
# See docs/testing.md, "Fuzzing".
set -euo pipefail
cd "$(dirname "$0")/.."

secs=${1:-20}
if [ "$secs" = 0 ]; then
  echo "== fuzz: skipped (0 seconds)"
  exit 0
fi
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
  work="fuzz/target/corpus/$target"
  mkdir -p "$work" "fuzz/artifacts/$target"
  echo "== fuzz $target (${secs} s)"
  # The first corpus folder receives new inputs; the committed seeds are only read.
  # Progress lines (NEW, REDUCE, pulse) are left out of the log; the rest is shown.
  status=0
  cargo fuzz run "${flags[@]}" "$target" "$work" "fuzz/corpus/$target" -- \
    -max_total_time="$secs" -rss_limit_mb="$rss_mb" -timeout=10 -print_final_stats=1 \
    >"fuzz/target/$target.log" 2>&1 || status=$?
  grep -v -E '^#[0-9]+[[:space:]]+(NEW|REDUCE|pulse)' "fuzz/target/$target.log" || true
  if [ "$status" -ne 0 ]; then
    failed+=("$target")
  fi
done
echo "== fuzzing took $(($(date +%s) - start)) s (build $((built - start)) s)"
if [ ${#failed[@]} -gt 0 ]; then
  echo "fuzz: crashes in: ${failed[*]} (inputs under fuzz/artifacts/)" >&2
  exit 1
fi
