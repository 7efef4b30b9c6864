#!/usr/bin/env bash
# One big job through `aobake serve`, baked out of core (docs/benchmarks.md, "Out of core", "In
# the service"): submit INPUT under --memory-budget BUDGET, poll until it ends, fetch the result.
# Prints the upload, bake and download times, the server's and the tiled child's peak RSS
# (VmHWM, polled each second), the report's stages and the progress values seen.
#
#   scripts/bench-service-big.sh target/release/aobake 700M /tmp/bunny-10m.ply
#   QUERY="?output=ply" scripts/bench-service-big.sh target/release/aobake 2G /tmp/bunny-100m.ply
set -euo pipefail
bin=$1 budget=$2 input=$3
port=${PORT:-18080}
dir=$(mktemp -d)
trap 'kill "$server" 2>/dev/null || true; rm -rf "$dir"' EXIT
mkdir "$dir/work"
"$bin" serve --listen "127.0.0.1:$port" --data-dir "$dir/data" --work-dir "$dir/work" \
    --memory-budget "$budget" --max-points 2000000000 --max-body 40000000000 \
    --max-queued-bytes 80000000000 --max-result-bytes 80000000000 >"$dir/serve.log" 2>&1 &
server=$!
base="http://127.0.0.1:$port"
until curl -sf "$base/livez" >/dev/null; do sleep 0.1; done
hwm() { awk '/VmHWM/ {print $2}' "/proc/$1/status" 2>/dev/null || true; }
field() { grep -o "\"$1\":[^,}]*" | head -1 | cut -d: -f2 | tr -d '"'; }
t0=$(date +%s.%N)
id=$(curl -sf -X POST -H 'Content-Type: application/x-ply' -T "$input" "$base/v1/jobs${QUERY:-}" | field id)
t1=$(date +%s.%N)
child_peak=0 seen=""
while true; do
    view=$(curl -sf "$base/v1/jobs/$id")
    status=$(echo "$view" | field status)
    seen="$seen $(echo "$view" | field progress)"
    for p in $(pgrep -f tiles-child || true); do
        h=$(hwm "$p"); [ -n "$h" ] && [ "$h" -gt "$child_peak" ] && child_peak=$h
    done
    case $status in succeeded|failed|cancelled) break ;; esac
    sleep 1
done
t2=$(date +%s.%N)
curl -sf -o "$dir/result" "$base/v1/jobs/$id/result" || true
t3=$(date +%s.%N)
echo "status: $status"
echo "upload $(echo "$t1 - $t0" | bc) s, submit to done $(echo "$t2 - $t1" | bc) s, download $(echo "$t3 - $t2" | bc) s ($(stat -c %s "$dir/result" 2>/dev/null || echo 0) bytes)"
echo "peak RSS: server $(hwm "$server") kB, tiled child $child_peak kB"
echo "$view" | python3 -c 'import sys, json; v = json.load(sys.stdin); r = v.get("report") or {}
print("tiles", r.get("params", {}).get("tiles", {}).get("count"), [(s["name"], round(s["seconds"], 2)) for s in r.get("stages", [])], v.get("error") or "")'
echo "progress seen: $(echo $seen | tr ' ' '\n' | uniq | tr '\n' ' ')"
echo "left in the work folder: $(ls "$dir/work" | wc -l)"
