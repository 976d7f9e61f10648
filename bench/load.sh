#!/usr/bin/env bash
# Load bench of `vgloc serve` (a bench, not a test; numbers in BENCHMARKS.md, "Service").
#
#   bench/load.sh [efficientnet-lite0|tiny]
#
# Builds (once, under $WORK) the 200-place synthetic city at 240×320 and a GeM database with
# the chosen backbone, starts `vgloc serve` on a free loopback port with the default limits,
# and drives it with examples/load.rs: for each N in $CLIENTS, N concurrent clients send
# $REQUESTS requests each (query images of the city). $THREADS is passed to
# `vgloc --threads` (0: every core). RUNTIMES="tract onnxruntime" ROUNDS=3 serves with
# each runtime in turn, three times. The server stops on exit.
set -euo pipefail
cd "$(dirname "$0")/.."
model=${1:-efficientnet-lite0}
work=${WORK:-runs/bench-service}
clients=${CLIENTS:-1 2 4 8}
requests=${REQUESTS:-50}
threads=${THREADS:-0}
runtimes=${RUNTIMES:-auto}
rounds=${ROUNDS:-1}

cargo build --release --bin vgloc --example load
v=target/release/vgloc
mkdir -p "$work"
[ -f "$work/city/synth.json" ] || "$v" synth --out "$work/city" --places 200 --size 240 320
case "$model" in
  tiny) [ -f "$work/models/tiny.onnx" ] || "$v" models build tiny --out "$work/models" ;;
  efficientnet-lite0)
    [ -f "$work/models/$model.onnx" ] || "$v" models import "$model" --out "$work/models" ;;
  *) echo "unknown model $model (efficientnet-lite0 or tiny)" >&2; exit 2 ;;
esac
db="$work/$model-gem.vgdb"
[ -f "$db" ] || "$v" index --model "$work/models/$model.onnx" --aggregator gem \
  --resize 240 320 --database "$work/city" --out "$db"

# One server per runtime and round, the runtimes interleaved (a shared machine slows them
# alike); each stops before the next starts.
serve_and_load() {
  local rt=$1
  "$v" --threads "$threads" serve --db "$db" --bind 127.0.0.1:0 --runtime "$rt" \
    >"$work/serve.out" 2>"$work/serve.log" &
  pid=$!
  trap 'kill -TERM $pid 2>/dev/null || true; wait $pid 2>/dev/null || true' EXIT
  addr=
  for _ in $(seq 300); do
    addr=$(sed -n 's#^listening on ##p' "$work/serve.out")
    if [ -n "$addr" ] && curl -sf "$addr/readyz" >/dev/null; then break; fi
    sleep 0.1
  done
  [ -n "$addr" ] || { echo "the server did not start; see $work/serve.log" >&2; exit 1; }
  echo "server $addr, model $model, runtime $(curl -s "$addr/v1/info" | sed 's/.*"runtime":"\([a-z]*\)".*/\1/'), --threads $threads, $(nproc) cores, load average: $(cut -d' ' -f1-3 /proc/loadavg)"
  for c in $clients; do
    echo "== $c clients × $requests requests"
    target/release/examples/load --url "$addr" --images "$work/city/images/test/queries" \
      --clients "$c" --requests "$requests"
  done
  kill -TERM $pid; wait $pid 2>/dev/null || true
}

for round in $(seq "$rounds"); do
  for rt in $runtimes; do
    echo "#### round $round, runtime $rt"
    serve_and_load "$rt"
  done
done
