#!/usr/bin/env bash
# The HTTP service benchmark (docs/benchmarks.md, the service benchmark): builds the release server, then runs
# examples/bench_service.rs against it on loopback: N clients POST a 10k-point cloud to /v1/bake
# for 30 s, then 10x the clients against a small queue. Arguments go to the example
# (--clients, --seconds, --points, --no-overload, ...).
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release --bin aobake
cargo run --quiet --example bench_service -- --server target/release/aobake "$@"
