#!/usr/bin/env bash
# In-RAM vs Milvus, same database and spec, through `POST /localize` (a bench, not a test;
# numbers in BENCHMARKS.md, "Milvus"). Run it beside a private Milvus:
#
#   deploy/milvus-netns.sh bench/milvus.sh
#
# Builds (once, under $WORK) the $PLACES-place synthetic city at 96×128 and a GeM database of
# the tiny model under $SPEC, pushes it into Milvus (import time), starts `vgloc serve` on the
# file and two replicas on the collection, and sends each $REQUESTS sequential requests with
# curl, then both replicas at once.
set -euo pipefail
cd "$(dirname "$0")/.."
: "${VGLOC_TEST_MILVUS:?run me under deploy/milvus-netns.sh}"
work=${WORK:-runs/bench-milvus}
places=${PLACES:-200}
spec=${SPEC:-Flat}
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
# serve NAME DB: starts a server in this shell (so that the trap stops it) and sets $addr.
serve() {
  "$v" serve --db "$2" --bind 127.0.0.1:0 >"$work/$1.out" 2>"$work/$1.log" &
  pids+=($!)
  addr=
  for _ in $(seq 600); do
    addr=$(sed -n 's#^listening on ##p' "$work/$1.out")
    if [ -n "$addr" ] && curl -sf "$addr/readyz" >/dev/null; then return; fi
    sleep 0.1
  done
  echo "server $1 did not start; see $work/$1.log" >&2; exit 1
}
serve file "$db"; file=$addr
serve replica-a "$url"; a=$addr
serve replica-b "$url"; b=$addr
echo "spec $spec, $(curl -s "$file/v1/info" | sed 's/.*"database_images":\([0-9]*\).*/\1/') images, $(nproc) cores, load average: $(cut -d' ' -f1-3 /proc/loadavg)"
# load URL: $REQUESTS sequential POST /localize (k=10) over the query images with curl;
# prints QPS and client latency p50 / p99 in ms, and the server's mean match time.
load() {
  local imgs=("$work"/city/images/test/queries/*.jpg) t0 t1 out=$(mktemp)
  t0=$(date +%s.%N)
  for i in $(seq 0 $((requests - 1))); do
    curl -s -o "$out.body" -w '%{time_total}\n' -H 'Content-Type: image/jpeg' \
      --data-binary @"${imgs[$((i % ${#imgs[@]}))]}" "$1/localize?k=10" >>"$out"
    sed -n 's/.*"match":\([0-9.]*\).*/\1/p' "$out.body" >>"$out.match"
  done
  t1=$(date +%s.%N)
  sort -n "$out" | awk -v n="$requests" -v s="$(echo "$t1 - $t0" | bc)" \
    '{a[NR]=$1*1000} END {printf "QPS %.1f  p50 %.1f ms  p99 %.1f ms", n/s, a[int(n*0.5+0.5)], a[int(n*0.99+0.5)]}'
  awk '{m+=$1} END {printf "  server match %.2f ms\n", m/NR}' "$out.match"
  rm -f "$out" "$out.body" "$out.match"
}
echo "== in RAM ($db), $requests requests"; load "$file"
echo "== Milvus ($url), $requests requests"; load "$a"
echo "== two Milvus replicas at once, $requests requests each"
load "$a" > "$work/a.txt" & la=$!
load "$b" > "$work/b.txt"
wait $la
echo "-- replica A"; cat "$work/a.txt"; echo "-- replica B"; cat "$work/b.txt"
