#!/usr/bin/env bash
# Progressive JPEG scan bombs against `vgloc serve` (issue 35; a bench, not a test; numbers
# in RELIABILITY.md, "Hostile JPEGs"). Needs Pillow (pip install pillow) for the files.
#
#   bench/scan-bombs.sh [CORRIDOR_TEST_DIR] [WORK_DIR]
#
# Serves the corridor GeM database (EfficientNet-Lite0 at 120×160) twice: with the default
# config (the bombs are refused: 422 latency, a normal photo beside three bomb senders, a
# 12 MP progressive photo), then with VGLOC_MAX_JPEG_SCANS raised past the bombs and a 3 s
# timeout (the decodes must stop at the 504: the server's CPU from /proc after it).
set -euo pipefail
cd "$(dirname "$0")/.."
data=${1:-../shared/data/corridor/derived_gmberton_pseudo_utm/images/test}
work=${2:-runs/scan-bombs}
mkdir -p "$work"
cargo build --release -q --bin vgloc
vg=target/release/vgloc
[ -f "$work/efficientnet-lite0.onnx" ] || $vg models import efficientnet-lite0 --out "$work"
[ -f "$work/db.vgdb" ] || $vg index --model "$work/efficientnet-lite0.onnx" \
  --database "$data/database" --aggregator gem --out "$work/db.vgdb" 2>/dev/null
photo=$(find "$data/queries" -name '*.jpg' | sort | sed -n 1p)

serve() { # env assignments..., then runs the bench mode "$mode"
  env "$@" $vg serve --db "$work/db.vgdb" --bind 127.0.0.1:0 >"$work/serve.out" \
    2>"$work/serve.log" &
  pid=$!
  trap 'kill -TERM $pid 2>/dev/null || true; wait $pid 2>/dev/null || true' EXIT
  for _ in $(seq 100); do grep -q listening "$work/serve.out" && break; sleep 0.1; done
  url=$(sed -n 's/^listening on //p' "$work/serve.out")
  until curl -sf "$url/readyz" >/dev/null; do sleep 0.1; done
}
stop() { kill -TERM "$pid"; wait "$pid" 2>/dev/null || true; trap - EXIT; }

echo "## default config (limits.max_jpeg_scans = 100)"
serve VGLOC_REQUEST_TIMEOUT_MS=30000
python3 bench/scan_bombs.py refuse "$url" "$photo"
stop
echo "## VGLOC_MAX_JPEG_SCANS=1000000 VGLOC_REQUEST_TIMEOUT_MS=3000"
serve VGLOC_MAX_JPEG_SCANS=1000000 VGLOC_REQUEST_TIMEOUT_MS=3000
python3 bench/scan_bombs.py timeout "$url" "$pid" "$photo"
stop
