#!/usr/bin/env bash
# In RAM vs Milvus on the same descriptors under the same spec, with `vgloc bench store`
# (a bench, not a test; numbers in BENCHMARKS.md, "Milvus"). Run it beside a private Milvus:
#
#   deploy/milvus-netns.sh bench/milvus-store.sh
#
# 1. the synthetic city export: `vgloc synth --places 1000 --distractors 4` at 96×128 (5000
#    database images, 1000 queries), the tiny model + NetVLAD-64 (4096-d), `vgloc export`;
# 2. a clustered set of $N × 256 unit vectors ($NQ queries, 2000 places) drawn in memory.
# Each: Flat and HNSW32, import (build / push), Recall@1/5, top-10 recall, 1 and 2 clients.
set -euo pipefail
cd "$(dirname "$0")/.."
: "${VGLOC_TEST_MILVUS:?run me under deploy/milvus-netns.sh}"
work=${WORK:-runs/bench-milvus-store}
n=${N:-200000}
nq=${NQ:-500}
v=target/release/vgloc
mkdir -p "$work"
[ -f "$work/city/synth.json" ] ||
  "$v" synth --out "$work/city" --places 1000 --distractors 4 --seed 1 --size 96 128
[ -f "$work/models/tiny.onnx" ] || "$v" models build tiny --out "$work/models"
[ -f "$work/city.vgdb" ] || "$v" index --model "$work/models/tiny.onnx" --aggregator netvlad \
  --clusters 64 --resize 96 128 --database "$work/city" --out "$work/city.vgdb"
[ -f "$work/export/queries.npy" ] || "$v" export --db "$work/city.vgdb" --queries "$work/city" --out "$work/export"
"$v" bench store --database "$work/export/database.npy" --queries "$work/export/queries.npy" \
  --spec Flat --spec HNSW32 --milvus "$VGLOC_TEST_MILVUS" --max-queries "$nq" \
  --json "$work/city.json" | tee "$work/city.md"
"$v" bench store --clustered "$n" --dim 256 --num-queries "$nq" --spec Flat --spec HNSW32 \
  --milvus "$VGLOC_TEST_MILVUS" --json "$work/clustered.json" | tee "$work/clustered.md"
