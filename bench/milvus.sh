#!/usr/bin/env bash
# In-RAM vs Milvus, same database and spec, through `POST /localize` (a bench, not a test;
# numbers in BENCHMARKS.md, "Milvus"). Run it beside a private Milvus:
#
#   deploy/milvus-netns.sh bench/milvus.sh
#
# Builds (once, under $WORK) the $PLACES-place synthetic city at 96×128 and a GeM database of
# the tiny model under $SPEC, pushes it into Milvus (import time), starts `vgloc serve` on the
# file and two replicas on the collection, and drives each with examples/load.rs ($CLIENTS
# concurrent clients × $REQUESTS requests), then both replicas at once.
set -euo pipefail
cd "$(dirname "$0")/.."
: "${VGLOC_TEST_MILVUS:?run me under deploy/milvus-netns.sh}"
work=${WORK:-runs/bench-milvus}
places=${PLACES:-200}
spec=${SPEC:-Flat}
clients=${CLIENTS:-1 4}
requests=${REQUESTS:-50}
v=target/release/vgloc
mkdir -p "$work"
[ -f "$work/city/synth.json" ] || "$v" synth --out "$work/city" --places "$places" --size 96 128
[ -f "$work/models/tiny.onnx" ] || "$v" models build tiny --out "$work/models"
db="$work/city-${spec//,/_}.vgdb"
[ -f "$db" ] || "$v" index --model "$work/models/tiny.onnx" --aggregator gem --resize 96 128 \
  --database "$work/city" --index "$spec" --out "$db"
url="milvus://$VGLOC_TEST_MILVUS/bench_${spec//,/_}"
"$v" push --db "$db" --to "$url" --replace

pids=()
trap 'for p in "${pids[@]}"; do kill -TERM "$p" 2>/dev/null || true; wait "$p" 2>/dev/null || true; done' EXIT
serve() { # serve NAME DB → prints the address
  "$v" serve --db "$2" --bind 127.0.0.1:0 >"$work/$1.out" 2>"$work/$1.log" &
  pids+=($!)
  local addr=
  for _ in $(seq 600); do
    addr=$(sed -n 's#^listening on ##p' "$work/$1.out")
    if [ -n "$addr" ] && curl -sf "$addr/readyz" >/dev/null; then echo "$addr"; return; fi
    sleep 0.1
  done
  echo "server $1 did not start; see $work/$1.log" >&2; exit 1
}
file=$(serve file "$db")
a=$(serve replica-a "$url")
b=$(serve replica-b "$url")
echo "spec $spec, $(curl -s "$file/v1/info" | sed 's/.*"database_images":\([0-9]*\).*/\1/') images, $(nproc) cores, load average: $(cut -d' ' -f1-3 /proc/loadavg)"
load() { target/release/examples/load --url "$1" --images "$work/city/images/test/queries" --clients "$2" --requests "$requests"; }
for c in $clients; do
  echo "== in RAM ($db), $c clients × $requests requests"; load "$file" "$c"
  echo "== Milvus ($url), $c clients × $requests requests"; load "$a" "$c"
done
c=${clients##* }
echo "== two Milvus replicas at once, $c clients × $requests requests each"
load "$a" "$c" > "$work/a.txt" & la=$!
load "$b" "$c" > "$work/b.txt"
wait $la
echo "-- replica A"; cat "$work/a.txt"; echo "-- replica B"; cat "$work/b.txt"
