#!/usr/bin/env bash
# Real photos at network speed (BENCHMARKS.md, "Phone-size photos"): one `vgloc serve` on DB
# (default: the demo's trained NetVLAD database) and bench/photos.py, which times
# `/localize` on a pre-sized photo and the same photo as a 12 MP baseline JPEG, a 12 MP
# progressive JPEG and a 12 MP PNG, with Pillow's decode + resize (with and without
# `draft`) on the baseline file, round by round, and prints the ratios.
#
#   bench/photos.sh [DB] [PHOTO]      (after `vgloc demo`; .venv-bench with pillow, numpy)
#
# The 12 MP PNG (noisy, about 24 MB) is over the default limits.max_body_bytes (16 MiB):
# this server takes 32 MiB. VGLOC_RUNTIME=tract for the built-in runtime.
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
serve VGLOC_DB="$PWD/$db" VGLOC_LOG=warn VGLOC_MAX_BODY_BYTES=33554432 ${VGLOC_RUNTIME:+VGLOC_RUNTIME=$VGLOC_RUNTIME}
"$PY" bench/photos.py --url "$url" --photo "$photo" --size 240 320 --rounds "${ROUNDS:-7}"
