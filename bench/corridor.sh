#!/usr/bin/env bash
# Recall@N of EfficientNet-Lite0 (ImageNet weights from PyPI, cut at the 112-channel
# stride-16 stage, 120×160, mean = std = 0.5) on the corridor dataset, for each aggregator.
# Usage: bench/corridor.sh [CORRIDOR_TEST_DIR] [WORK_DIR]
set -euo pipefail
cd "$(dirname "$0")/.."
data=${1:-../shared/data/corridor/derived_gmberton_pseudo_utm/images/test}
work=${2:-runs/corridor}
mkdir -p "$work"
cargo build --release -q
vg=target/release/vgloc
[ -f "$work/efficientnet-lite0.onnx" ] || $vg models import efficientnet-lite0 --out "$work"
model=$work/efficientnet-lite0.onnx
row() { # label, index flags...
  local label=$1; shift
  $vg index --model "$model" --database "$data/database" --out "$work/db.vgdb" "$@" 2>/dev/null
  $vg eval --db "$work/db.vgdb" --queries "$data/queries" --json "$work/r.json" >/dev/null 2>&1
  python3 -c "import json,sys; r=json.load(open('$work/r.json')); a=r['recall_at']; print('| $label | %d | %.1f | %.1f | %.1f | %.1f | %.1f |' % (r['descriptor_dim'], a['1'], a['5'], a['10'], a['20'], r['extraction_ms_per_image']))"
}
echo "| aggregator | dim | R@1 | R@5 | R@10 | R@20 | extraction ms/image |"
echo "|---|---|---|---|---|---|---|"
for l2 in before_pool none; do
  for agg in gem spoc mac rmac; do row "$agg, l2 $l2" --aggregator $agg --l2 $l2; done
done
for seed in 0 1 2 3; do row "netvlad-64, seed $seed" --aggregator netvlad --clusters 64 --seed $seed; done
row "netvlad-64 + pca 64, seed 0" --aggregator netvlad --clusters 64 --pca 64
