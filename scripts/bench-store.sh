#!/usr/bin/env bash
# The job store benchmarks (docs/benchmarks.md, "The job store"): builds the release binary,
# starts a throwaway PostgreSQL (Debian's, default durable settings: fsync on) in a temp folder,
# then runs
#   1. `aobake bench store` on SQLite and on PostgreSQL: each store call of a job's life, per
#      job, and claims per second with 32 concurrent claimers;
#   2. the service benchmark (examples/bench_service.rs) against the embedded store, and
#      against an API node with 1, 2 and 4 `aobake worker` processes on PostgreSQL;
#   3. with OLD=path/to/aobake (a build with the in-memory queue), the service benchmark
#      against it, alternated with the embedded store's run.
# SECONDS_PER_RUN (default 10) sets each service run's length.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release --bin aobake
cargo build --quiet --example bench_service
bin=$PWD/target/release/aobake
client=target/debug/examples/bench_service
secs=${SECONDS_PER_RUN:-10}

tmp=$(mktemp -d)
pgbin=$(ls -d /usr/lib/postgresql/*/bin | sort -V | tail -n1)
as_pg=()
if [ "$(id -u)" = 0 ]; then
  chown postgres: "$tmp"
  as_pg=(runuser -u postgres --)
fi
port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
cleanup() {
  (cd "$tmp" && "${as_pg[@]}" "$pgbin/pg_ctl" -D "$tmp/data" -m fast -w stop >/dev/null 2>&1) || true
  rm -rf "$tmp"
}
trap cleanup EXIT
(cd "$tmp" && "${as_pg[@]}" "$pgbin/initdb" -D "$tmp/data" -A trust -U aobake --no-instructions >/dev/null)
(cd "$tmp" && "${as_pg[@]}" "$pgbin/pg_ctl" -D "$tmp/data" -l "$tmp/log" -w \
  -o "-p $port -k $tmp -c listen_addresses=127.0.0.1 -c max_connections=200" start >/dev/null)
pg="postgres://aobake@127.0.0.1:$port/postgres"
mkdir -p "$tmp/work" && chmod 777 "$tmp/work"

echo "== aobake bench store"
"$bin" bench store --queue "sqlite://$tmp/work/bench.sqlite?mode=rwc" --blobs "$tmp/work/blobs-sqlite"
"$bin" bench store --queue "$pg" --blobs "$tmp/work/blobs-pg"

service() {
  "$client" --server "$bin" --seconds "$secs" --no-overload "$@"
}
echo "== service: embedded store (SQLite), one process"
service --server-arg="--data-dir=$tmp/work/embedded"
if [ -n "${OLD:-}" ]; then
  echo "== service: $OLD (the in-memory queue), then the embedded store again"
  "$client" --server "$OLD" --seconds "$secs" --no-overload
  service --server-arg="--data-dir=$tmp/work/embedded2"
fi
for n in 1 2 4; do
  echo "== service: API node + $n worker processes on PostgreSQL"
  "$pgbin/psql" -q -h 127.0.0.1 -p "$port" -U aobake -d postgres -c "DROP SCHEMA public CASCADE; CREATE SCHEMA public;"
  store=(--queue="$pg" --store="$tmp/work/blobs-fleet")
  service --server-arg=--workers=0 "${store[@]/#/--server-arg=}" \
    --worker-processes "$n" "${store[@]/#/--worker-arg=}" --worker-arg=--workers=1 \
    --worker-arg=--data-dir="$tmp/work/unused"
done
