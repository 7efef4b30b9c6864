#!/usr/bin/env bash
# 3D Tiles output against the .glb (docs/benchmarks.md, "3D Tiles output"): the bunny sampled
# once to a cloud of N points (default 1 000 000) with normals, then baked from that cloud to a
# .glb and to a tileset.json, alternately, RUNS times each (default 3). Prints per bake the
# wall time, the encode stage's seconds (the writer and the write) and the bytes on disk.
#
#   scripts/bench-tiles.sh [POINTS] [RUNS]
#
# AOBAKE_BIN=path/to/aobake skips the release build and runs that binary instead.
set -euo pipefail
cd "$(dirname "$0")/.."
points=${1:-1000000}
runs=${2:-3}
if [ -z "${AOBAKE_BIN:-}" ]; then
    cargo build --release --bin aobake
fi
bin=${AOBAKE_BIN:-$PWD/target/release/aobake}
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
"$bin" bake assets/bunny.ply --points "$points" -o "$work/cloud.ply" -q
mkdir "$work/web"
echo "output          wall_s  encode_s  bytes    files"
for run in $(seq "$runs"); do
    for out in cloud.glb web/tileset.json; do
        start=$(date +%s.%N)
        "$bin" bake "$work/cloud.ply" -o "$work/$out" --report "$work/report.json" -q
        end=$(date +%s.%N)
        encode=$(jq '.stages[] | select(.name == "encode") | .seconds' "$work/report.json")
        if [ "$out" = cloud.glb ]; then
            bytes=$(stat -c %s "$work/cloud.glb")
            files=1
        else
            bytes=$(du -sb --apparent-size "$work/web" | cut -f1)
            files=$(find "$work/web" -type f | wc -l)
        fi
        printf '%-15s %6.2f  %8.3f  %-8s %s\n' "$out" "$(echo "$end - $start" | bc)" "$encode" \
            "$bytes" "$files"
    done
done
