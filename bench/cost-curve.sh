#!/usr/bin/env bash
# Issue 23's cost curve: `vgloc bench index` against FAISS on 100 k, 1 M and 10 M clustered
# 256-d unit descriptors (bench/synthetic.py, seed 0), 1000 queries, k = 10, 2 threads, both
# engines at their best of three, spec by spec (vgloc, then FAISS, never both at once), the
# database read 250 000 rows at a time (--stream-rows) so that only the index is held.
# Flat, IVF1024,Flat and HNSW32 stop at 1 M (over 10 GB at 10 M: see BENCHMARKS.md); then
# the log-log plot and the table.  Usage: bench/cost-curve.sh [WORK_DIR] [SIZES...]   (sizes: 100k 1m 10m)
set -euo pipefail
cd "$(dirname "$0")/.."
work=${1:-runs/cost-curve}
shift || true
sizes=${*:-100k 1m 10m}
mkdir -p "$work"
cargo build --release -q
py=.venv-bench/bin/python
for s in $sizes; do
  case $s in
    100k) n=100000; specs="--spec Flat --spec IVF1024,Flat --spec IVF1024,PQ32 --spec HNSW32" ;;
    1m) n=1000000; specs="--spec Flat --spec IVF1024,Flat --spec IVF1024,PQ32 --spec HNSW32" ;;
    10m) n=10000000; specs="--spec IVF1024,PQ32" ;;
    *) echo "unknown size $s" >&2; exit 2 ;;
  esac
  data=$work/syn$s
  [ -f "$data/queries.npy" ] || nice -n 10 $py bench/synthetic.py --n $n --nq 1000 --dim 256 --out "$data"
  # shellcheck disable=SC2086 # the specs are separate words
  nice -n 10 target/release/vgloc --threads 2 bench index --compare-faiss --python $py \
    --min-time 0.5 --best-of 3 --stream-rows 250000 \
    --database "$data/database.npy" --queries "$data/queries.npy" --k 10 \
    $specs --nprobe 16 --ef-search 64 --json "$work/$s.json" 2>&1 | tee "$work/$s.log"
done
# The reports BENCHMARKS.md quotes are kept in docs/cost-curve/; the plot is drawn from them.
mkdir -p docs/cost-curve
for s in $sizes; do cp "$work/$s.json" docs/cost-curve/; done
$py bench/cost_curve.py --out docs/cost-curve.svg docs/cost-curve/100k.json docs/cost-curve/1m.json docs/cost-curve/10m.json
