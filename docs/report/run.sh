#!/usr/bin/env bash
# Reproduces docs/report/: `vgloc bench run` over {synthetic city, corridor} × {GeM,
# NetVLAD-64} × PCA {none, 64} × index {Flat, IVF16,Flat, PQ16, HNSW16} × test methods {hard_resize,
# five_crops, majority_voting}, with the ImageNet EfficientNet-Lite0 at its 120×160 input.
#
#   docs/report/run.sh [WORK_DIR]     (from the repository root; resumes if interrupted)
#
# The corridor comes from ../shared/data/corridor (or CORRIDOR=DIR); without it the report
# holds the synthetic city only, and says so.
set -euo pipefail
WORK=${1:-/tmp/vgloc-report}
VG=${VG:-"cargo run --release --quiet --"}
CORRIDOR=${CORRIDOR:-../shared/data/corridor/derived_gmberton_pseudo_utm/images/test}
mkdir -p "$WORK"
[ -f "$WORK/m/efficientnet-lite0.onnx" ] || $VG models import efficientnet-lite0 --out "$WORK/m"
[ -d "$WORK/city/images" ] || $VG synth --out "$WORK/city"
DATASETS="  { name = \"synthetic-city\", root = \"$WORK/city/images/test\" },"
if [ -d "$CORRIDOR" ]; then
  DATASETS="$DATASETS
  { name = \"corridor\", root = \"$(realpath "$CORRIDOR")\" },"
else
  echo "note: no corridor at $CORRIDOR (set CORRIDOR=DIR): the report covers the synthetic city only" >&2
fi
cat > "$WORK/grid.toml" <<TOML
models = [{ path = "$WORK/m/efficientnet-lite0.onnx" }]
datasets = [
$DATASETS
]
aggregators = ["gem", "netvlad"]
pca_dims = [0, 64]
index_specs = ["Flat", "IVF16,Flat", "PQ16", "HNSW16"]
test_methods = ["hard_resize", "five_crops", "majority_voting"]
recall = [1, 5, 10, 20]
threshold_m = 25.0
majority_weight = 0.01
TOML
$VG bench run --grid "$WORK/grid.toml" --out "$WORK/out"
cp "$WORK"/out/results.{md,csv,json} "$WORK"/out/*.svg docs/report/
