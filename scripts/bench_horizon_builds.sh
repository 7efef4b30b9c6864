#!/usr/bin/env bash
# The horizon speed of two builds, alternated in one run (docs/benchmarks.md, "Horizon and raycast at
# 300 000 points" table): the bunny sampled to 300 000 points, `--device cpu`, the default
# method (horizon, S = 8) and radius; prints the index and ao stages of each bake, and whether
# the two builds wrote the same _AO. Repeated runs of one build spread by up to 30% on a shared
# 2-core machine, so only compare builds inside one run of this script.
#
#   scripts/bench_horizon_builds.sh OLD_AOBAKE NEW_AOBAKE [ROUNDS] [POINTS]
set -euo pipefail
cd "$(dirname "$0")/.."
old=${1:?usage: $0 OLD_AOBAKE NEW_AOBAKE [ROUNDS] [POINTS]}
new=${2:?usage: $0 OLD_AOBAKE NEW_AOBAKE [ROUNDS] [POINTS]}
rounds=${3:-3}
points=${4:-300000}
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
for round in $(seq "$rounds"); do
  for which in old new; do
    bin=$old
    [ "$which" = new ] && bin=$new
    "$bin" bake assets/bunny.ply -o "$tmp/$which.glb" --points "$points" --device cpu \
      --report "$tmp/$which.json"
    python3 - "$tmp/$which.json" "$which" "$round" <<'PY'
import json, sys
r = json.load(open(sys.argv[1]))
ms = {s["name"]: round(s["seconds"] * 1000, 1) for s in r["stages"]}
print(f"round {sys.argv[3]} {sys.argv[2]}: index {ms['index']} ms, ao {ms['ao']} ms")
PY
  done
done
python3 - "$tmp/old.glb" "$tmp/new.glb" <<'PY'
import json, struct, sys
def ao(path):
    b = open(path, "rb").read()
    n = struct.unpack_from("<I", b, 12)[0]
    doc = json.loads(b[20:20 + n])
    off = 20 + n
    blob = b[off + 8:off + 8 + struct.unpack_from("<I", b, off)[0]]
    acc = doc["accessors"][doc["meshes"][0]["primitives"][0]["attributes"]["_AO"]]
    view = doc["bufferViews"][acc["bufferView"]]
    start = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    return struct.unpack_from(f"<{acc['count']}f", blob, start)
a, b = ao(sys.argv[1]), ao(sys.argv[2])
diff = max(abs(x - y) for x, y in zip(a, b))
print(f"_AO of the last bakes: {len(a)} points, largest difference {diff}")
PY
