#!/usr/bin/env bash
# Load bench of `vgloc serve` (a bench, not a test; numbers in BENCHMARKS.md, "Service").
#
#   bench/load.sh [efficientnet-lite0|tiny]
#
# Builds (once, under $WORK) the 200-place synthetic city at 240×320 and a GeM database with
# the chosen backbone, starts `vgloc serve` on a free loopback port with the default limits,
# and drives it with examples/load.rs: for each N in $CLIENTS, N concurrent clients send
# $REQUESTS requests each (query images of the city; SIZE="480 640" with another $WORK
# for the thesis's resolution). $THREADS is passed to
# `vgloc --threads` (0: every core). RUNTIMES="tract onnxruntime" ROUNDS=3 serves with
# each runtime in turn, three times. LIMIT=1 also measures, right before and after each
# server, the limit cores ÷ per-image extraction time (`vgloc --threads 1 bench extract`,
# median ms of a single-threaded run alone, same runtime and input), and prints each
# throughput as a share of it and the server's CPU per request (from /proc): on a VM whose
# speed wanders between minutes only a limit measured in the same minute is comparable.
# The server stops on exit.
set -euo pipefail
cd "$(dirname "$0")/.."
model=${1:-efficientnet-lite0}
work=${WORK:-runs/bench-service}
clients=${CLIENTS:-1 2 4 8}
requests=${REQUESTS:-50}
threads=${THREADS:-0}
runtimes=${RUNTIMES:-auto}
rounds=${ROUNDS:-1}
limit=${LIMIT:-0}
size=${SIZE:-240 320} # the city's images, the network input and the limit's input
cores=$(nproc)

cargo build --release --bin vgloc --example load
v=target/release/vgloc
mkdir -p "$work"
[ -f "$work/city/synth.json" ] || "$v" synth --out "$work/city" --places 200 --size $size
case "$model" in
  tiny) [ -f "$work/models/tiny.onnx" ] || "$v" models build tiny --out "$work/models" ;;
  efficientnet-lite0)
    [ -f "$work/models/$model.onnx" ] || "$v" models import "$model" --out "$work/models" ;;
  *) echo "unknown model $model (efficientnet-lite0 or tiny)" >&2; exit 2 ;;
esac
db="$work/$model-gem.vgdb"
[ -f "$db" ] || "$v" index --model "$work/models/$model.onnx" --aggregator gem \
  --resize $size --database "$work/city" --out "$db"

# Median ms of one single-threaded run of the backbone alone on runtime $1.
solo_ms() {
  "$v" --threads 1 bench extract --model "$work/models/$model.onnx" --resize $size \
    --runtime "$1" --min-time 2 --json "$work/solo.json" >/dev/null 2>&1
  python3 -c 'import json,sys; print("%.3f" % json.load(open(sys.argv[1]))["rows"][0]["ms_per_batch_median"])' \
    "$work/solo.json"
}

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
    cpu0=$(awk '{print $14 + $15}' "/proc/$pid/stat")
    target/release/examples/load --url "$addr" --images "$work/city/images/test/queries" \
      --clients "$c" --requests "$requests" | tee "$work/load.out"
    cpu1=$(awk '{print $14 + $15}' "/proc/$pid/stat")
    rps=$(awk '/^throughput/ {print $2}' "$work/load.out")
    echo "server CPU per request: $(awk -v a="$cpu0" -v b="$cpu1" -v n=$((c * requests)) -v hz="$(getconf CLK_TCK)" 'BEGIN {printf "%.2f", (b - a) * 1000 / hz / n}') ms"
    last_rps[$c]=$rps
  done
  kill -TERM $pid; wait $pid 2>/dev/null || true
}

declare -A last_rps

for round in $(seq "$rounds"); do
  for rt in $runtimes; do
    echo "#### round $round, runtime $rt"
    [ "$limit" = 1 ] && before=$(solo_ms "$rt")
    serve_and_load "$rt"
    if [ "$limit" = 1 ]; then
      after=$(solo_ms "$rt")
      for c in $clients; do
        awk -v rt="$rt" -v r="$round" -v c="$c" -v rps="${last_rps[$c]}" -v b="$before" \
          -v a="$after" -v n="$cores" 'BEGIN {
            lim = n * 1000 / ((a + b) / 2)
            printf "limit round %s %s: solo %.2f / %.2f ms -> %d cores / extraction = %.1f req/s; %s clients %.1f req/s = %.0f %%\n", r, rt, b, a, n, lim, c, rps, 100 * rps / lim }'
      done
    fi
  done
done
