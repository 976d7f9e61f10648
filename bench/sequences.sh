#!/usr/bin/env bash
# Sequence Recall@N grid (issue #6): seq2seq with seqvlad / cat / mean at F = 1, 3, 5, 7,
# query frames in normal / reverse / shuffled order, on the corridor (VPR-Bench layout,
# original ground_truth_new.npy) with EfficientNet-Lite0 at 120×160 + NetVLAD-64 per frame.
# With DATASET=synth it runs on the synthetic city instead (vgloc synth --places 120 --seed 1;
# frames ordered by the place-id field 7, routes split at gaps over 40 m, positives within 25 m).
# Usage: [DATASET=corridor|synth] bench/sequences.sh [DATA_ROOT] [WORK_DIR] [SEEDS]
set -euo pipefail
cd "$(dirname "$0")/.."
dataset=${DATASET:-corridor}
work=${2:-runs/seq}
if [ "$dataset" = synth ]; then
  data=${1:-$work/city}
  [ -d "$data/images" ] || target/release/vgloc synth --out "$data" --places 120 --seed 1 2>/dev/null || cargo run --release -q -- synth --out "$data" --places 120 --seed 1
  seqflags=(--seq-order-field 7 --seq-max-gap 40)
else
  data=${1:-../shared/data/corridor}
  seqflags=()
fi
seeds=${3:-0}
mkdir -p "$work"
cargo build --release -q
vg=target/release/vgloc
[ -f "$work/efficientnet-lite0.onnx" ] || $vg models import efficientnet-lite0 --out "$work"
model=$work/efficientnet-lite0.onnx
r1() { python3 -c "import json; r=json.load(open('$1')); a=r['recall_at']; print('%.1f | %.1f | %d | %d' % (a['1'], a['5'], r['num_queries'], r['descriptor_dim']))"; }
echo "| seed | F | aggregator | order | R@1 | R@5 | queries | dim |"
echo "|---|---|---|---|---|---|---|---|"
for seed in $seeds; do
  for f in 1 3 5 7; do
    for agg in seqvlad cat mean; do
      $vg index --model "$model" --database "$data" --out "$work/s.vgdb" --aggregator netvlad --clusters 64 \
        --seed "$seed" --seq-len "$f" --seq-aggregator "$agg" "${seqflags[@]}" 2>/dev/null
      for order in normal reverse shuffle; do
        [ "$f" = 1 ] && [ "$order" != normal ] && continue
        $vg eval --db "$work/s.vgdb" --queries "$data" --mode seq2seq --order "$order" --recall 1,5 "${seqflags[@]}" \
          --json "$work/r.json" >/dev/null 2>&1
        echo "| $seed | $f | $agg | $order | $(r1 "$work/r.json") |"
      done
    done
  done
done
