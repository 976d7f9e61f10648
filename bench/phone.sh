#!/usr/bin/env bash
# Phone-size photos against Pillow (BENCHMARKS.md, "Phone-size photos"): a `vgloc serve` on
# DB (default: the demo's trained NetVLAD database) and bench/phone.py, which sends a 12 MP
# JPEG and a pre-sized one made from a city query and times Pillow's decode + resize of the
# same file, round by round.
#
#   bench/phone.sh [DB] [PHOTO]      (after `vgloc demo`; .venv-bench with pillow)
set -euo pipefail
cd "$(dirname "$0")/.."
. .ci/lib.sh
need_vgloc
db=${1:-runs/demo/effnet-lite0netvlad-64trained.vgdb}
queries=(runs/demo/city/images/test/queries/*.jpg)
photo=${2:-${queries[0]}}
PY=.venv-bench/bin/python
[ -x "$PY" ] || { python3 -m venv .venv-bench && "$PY" -m pip install -q numpy pillow; }
make_work
SERVE_DIR=$PWD
serve VGLOC_DB="$PWD/$db" VGLOC_LOG=warn
"$PY" bench/phone.py --url "$url" --photo "$photo" --size 240 320 --rounds "${ROUNDS:-7}"
