#!/usr/bin/env bash
# Soak test of `vgloc serve` (a bench, not a test; figures in RELIABILITY.md, "Soak").
#
#   bench/soak.sh [--seconds N] [--clients N]      (defaults: 600 s, 16 clients)
#
# Builds (once, under $WORK) a 120-place synthetic city at 96×128, the tiny backbone, a GeM
# image database and a 3-frame `mean` sequence database, then starts two `vgloc serve`
# (the image database with an admin token, for /localize and adds; the sequence database for
# /localize-seq: a sequence database takes no adds) on free loopback ports, and runs
# examples/soak for the duration: a mix of /localize, /localize-seq, malformed requests
# and authenticated adds. The client samples both servers' RSS every second and checks
# their /metrics against its own counts; it exits non-zero on any 5xx, unexpected status or
# disagreement. Servers and client run under `nice -n ${NICE:-10}`; both servers stop on exit.
set -euo pipefail
cd "$(dirname "$0")/.."
seconds=600
clients=16
while [ $# -gt 0 ]; do
  case "$1" in
    --seconds) seconds=$2; shift 2 ;;
    --clients) clients=$2; shift 2 ;;
    *) echo "usage: bench/soak.sh [--seconds N] [--clients N]" >&2; exit 2 ;;
  esac
done
work=${WORK:-runs/soak}
nice=${NICE:-10}

cargo build --release --bin vgloc --example soak
v=target/release/vgloc
mkdir -p "$work"
[ -f "$work/city/synth.json" ] || "$v" synth --out "$work/city" --places 120 --size 96 128
[ -f "$work/models/tiny.onnx" ] || "$v" models build tiny --out "$work/models"
index() {
  [ -f "$1" ] || "$v" index --model "$work/models/tiny.onnx" --aggregator gem --resize 96 128 \
    --database "$work/city" --out "$@"
}
index "$work/image.vgdb"
index "$work/seq.vgdb" --seq-len 3 --seq-order-field 7 --seq-max-gap 40 --seq-aggregator mean
# A fresh copy each run, so that adds (and their snapshots) never touch the built database.
cp "$work/image.vgdb" "$work/image-run.vgdb"
(umask 077; head -c 32 /dev/urandom | base64 > "$work/token")

pids=()
stop() {
  for p in "${pids[@]}"; do kill -TERM "$p" 2>/dev/null || true; done
  for p in "${pids[@]}"; do wait "$p" 2>/dev/null || true; done
}
trap stop EXIT
serve() { # name db [env...]
  local name=$1 db=$2; shift 2
  env "$@" nice -n "$nice" "$v" serve --db "$db" --bind 127.0.0.1:0 \
    >"$work/$name.out" 2>"$work/$name.log" &
  pids+=($!)
}
serve image "$work/image-run.vgdb" VGLOC_ADMIN_TOKEN_FILE="$work/token"
serve seq "$work/seq.vgdb"
url() { # name: waits for the server's address and readiness
  local addr=
  for _ in $(seq 300); do
    addr=$(sed -n 's#^listening on ##p' "$work/$1.out")
    if [ -n "$addr" ] && curl -sf "$addr/readyz" >/dev/null; then echo "$addr"; return; fi
    sleep 0.1
  done
  echo "the $1 server did not start; see $work/$1.log" >&2; exit 1
}
image_url=$(url image)
seq_url=$(url seq)
echo "servers: image $image_url (pid ${pids[0]}), seq $seq_url (pid ${pids[1]}); $(nproc) cores, load average $(cut -d' ' -f1-3 /proc/loadavg)"
nice -n "$nice" target/release/examples/soak --url "$image_url" --seq-url "$seq_url" \
  --images "$work/city/images/test/queries" --token-file "$work/token" \
  --pid "image=${pids[0]}" --pid "seq=${pids[1]}" --clients "$clients" --seconds "$seconds"
echo "load average after: $(cut -d' ' -f1-3 /proc/loadavg)"
