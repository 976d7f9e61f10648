#!/usr/bin/env bash
# Reproduces docs/test_time/results.{md,csv,json}: test-time methods × aggregators on the
# synthetic city and the corridor (VPR-Bench) with the ImageNet EfficientNet-Lite0.
# Usage: docs/test_time/run.sh [WORK_DIR]   (run from the repository root; resumes)
set -euo pipefail
WORK=${1:-/tmp/vgloc-test-time}
VG=${VG:-"cargo run --release --quiet --"}
CORRIDOR=$(realpath ../shared/data/corridor/derived_gmberton_pseudo_utm/images/test)
mkdir -p "$WORK"
[ -f "$WORK/m/efficientnet-lite0.onnx" ] || $VG models import efficientnet-lite0 --out "$WORK/m"
[ -d "$WORK/city/images" ] || $VG synth --out "$WORK/city"
cat > "$WORK/grid.toml" <<TOML
models = [{ path = "$WORK/m/efficientnet-lite0.onnx" }]
datasets = [
  { name = "synthetic-city", root = "$WORK/city/images/test" },
  { name = "corridor", root = "$CORRIDOR" },
]
aggregators = ["gem", "netvlad"]
pca_dims = [0]
index_specs = ["Flat"]
test_methods = ["hard_resize", "single_query", "central_crop", "five_crops", "nearest_crop", "majority_voting"]
recall = [1, 5, 10, 20]
threshold_m = 25.0
majority_weight = 0.01
TOML
$VG bench run --grid "$WORK/grid.toml" --out "$WORK/out"
cp "$WORK"/out/results.{md,csv,json} docs/test_time/
