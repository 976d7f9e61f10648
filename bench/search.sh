#!/usr/bin/env bash
# The search benchmarks of BENCHMARKS.md ("Search (index types, FAISS side by side)").
#
#   bench/search.sh [WORK_DIR]      (default /tmp/vgloc-search; needs ~2 GB and an hour on 2 cores)
#
# 1. realistic descriptors: a 5000-image synthetic city (1000 query places + 4000 distractor
#    places), EfficientNet-Lite0 + NetVLAD-64 (7168-d) and + GeM (112-d), exported to .npy;
# 2. synthetic clustered descriptors for size: 100k × 256;
# 3. `vgloc bench index` sweeps with FAISS side by side (same threads, batches, timing loop),
#    batch 100 and, for exact search, batch 1; then the SVG plot.
set -euo pipefail
cd "$(dirname "$0")/.."
W=${1:-/tmp/vgloc-search}
T=${THREADS:-2}
PY=.venv-bench/bin/python
[ -x "$PY" ] || { python3 -m venv .venv-bench && "$PY" -m pip install -q faiss-cpu numpy; }
cargo build --release
V=target/release/vgloc
MODEL=models/efficientnet-lite0.onnx
[ -f "$MODEL" ] || $V models import efficientnet-lite0 --out models

mkdir -p "$W"
[ -d "$W/city" ] || $V synth --out "$W/city" --places 1000 --distractors 4 --seed 1
for agg in netvlad gem; do
  if [ ! -f "$W/$agg/queries.npy" ]; then
    $V index --model "$MODEL" --resize 240 320 --aggregator "$agg" --database "$W/city" --out "$W/$agg.vgdb"
    $V export --db "$W/$agg.vgdb" --queries "$W/city" --out "$W/$agg"
  fi
done
[ -f "$W/syn100k/database.npy" ] || "$PY" bench/synthetic.py --n 100000 --nq 1000 --dim 256 --out "$W/syn100k"

bench() { $V --threads "$T" bench index --compare-faiss --python "$PY" --min-time 1 "$@"; }
for d in netvlad gem syn100k; do
  bench --database "$W/$d/database.npy" --queries "$W/$d/queries.npy" --json "$W/$d-ip.json" | tee "$W/$d-ip.txt"
  bench --database "$W/$d/database.npy" --queries "$W/$d/queries.npy" --spec Flat --batch 1 --max-queries 200 \
    --json "$W/$d-flat-b1.json" | tee "$W/$d-flat-b1.txt"
done
# L2 on the same unit descriptors: the inverted multi-index is L2-only in FAISS.
bench --database "$W/syn100k/database.npy" --queries "$W/syn100k/queries.npy" --metric l2 --spec IMI2x6,PQ32 \
  --spec IVF1024,PQ32 --nprobe 16,64,256,1024 --json "$W/syn100k-l2.json" | tee "$W/syn100k-l2.txt"

mkdir -p docs
$V bench plot --out docs/search-recall-vs-time.svg \
  --title "NetVLAD-64 7168-d, 5000 images (geo R@1)" --title "synthetic clustered 100k × 256 (recall of exact top-10)" \
  "$W/netvlad-ip.json" "$W/syn100k-ip.json"
