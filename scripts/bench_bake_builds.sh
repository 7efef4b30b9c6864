#!/usr/bin/env bash
# Whole CLI bakes of two builds of aobake, alternated in one run (docs/benchmarks.md, "Under 64
# bytes a point"): CLOUD baked with the defaults and `--device cpu` ROUNDS times by each,
# then the median of each build's wall time, of each stage and of the normals stage's PCA and
# orientation. Repeated runs of one build spread by up to 30% on a shared 2-core machine, so
# only compare builds inside one run of this script.
#
#   scripts/bench_bake_builds.sh OLD_AOBAKE NEW_AOBAKE CLOUD [ROUNDS]
set -euo pipefail
old=${1:?usage: $0 OLD_AOBAKE NEW_AOBAKE CLOUD [ROUNDS]}
new=${2:?usage: $0 OLD_AOBAKE NEW_AOBAKE CLOUD [ROUNDS]}
cloud=${3:?usage: $0 OLD_AOBAKE NEW_AOBAKE CLOUD [ROUNDS]}
rounds=${4:-9}
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
for round in $(seq "$rounds"); do
  for which in old new; do
    bin=$old
    [ "$which" = new ] && bin=$new
    start=$(date +%s%N)
    "$bin" bake "$cloud" -o "$tmp/$which.glb" --device cpu --report "$tmp/$which.json" --quiet
    end=$(date +%s%N)
    python3 - "$tmp/$which.json" "$which" $(((end - start) / 1000000)) >> "$tmp/rows" <<'PY'
import json, sys
r = json.load(open(sys.argv[1]))
row = {"build": sys.argv[2], "wall": float(sys.argv[3])}
for s in r["stages"]:
    row[s["name"]] = s["seconds"] * 1000
    for key in ("pca_seconds", "orient_seconds"):
        if key in s:
            row[key.split("_")[0]] = s[key] * 1000
print(json.dumps(row))
PY
  done
done
python3 - "$tmp/rows" "$rounds" <<'PY'
import json, statistics, sys
rows = [json.loads(line) for line in open(sys.argv[1])]
keys = [k for k in rows[0] if k != "build"]
print(f"medians of {sys.argv[2]} alternated rounds, milliseconds")
print("| build | " + " | ".join(keys) + " |")
print("|---" * (len(keys) + 1) + "|")
for build in ("old", "new"):
    mine = [r for r in rows if r["build"] == build]
    cells = [f"{statistics.median(r[k] for r in mine):.0f}" for k in keys]
    print(f"| {build} | " + " | ".join(cells) + " |")
PY
