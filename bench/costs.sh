#!/usr/bin/env bash
# FLOPs, parameters and size of the thesis's backbones (random weights) and of the imported
# EfficientNet-Lite0, at 480×640, as counted by `vgloc models info`.
# Usage: bench/costs.sh [WORK_DIR]
set -euo pipefail
cd "$(dirname "$0")/.."
work=${1:-runs/costs}
mkdir -p "$work"
cargo build --release -q
vg=target/release/vgloc
echo "| model | GFLOPs @480×640 | params (M) | size (MB, 2^20 bytes) | output shape |"
echo "|---|---|---|---|---|"
for arch in resnet18-conv4 resnet18-conv5 resnet50-conv4 resnet50-conv5 resnet101-conv4 resnet101-conv5 vgg16; do
  [ -f "$work/$arch.onnx" ] || $vg models build $arch --out "$work" >/dev/null
done
[ -f "$work/efficientnet-lite0.onnx" ] || $vg models import efficientnet-lite0 --out "$work" >/dev/null
for m in resnet18-conv4 resnet18-conv5 resnet50-conv4 resnet50-conv5 resnet101-conv4 resnet101-conv5 vgg16 efficientnet-lite0; do
  $vg models info "$work/$m.onnx" --resize 480 640 --json | python3 -c "
import json,sys; r=json.load(sys.stdin)
print('| $m | %.2f | %.2f | %.2f | %s |' % (r['flops']/1e9, r['params']/1e6, r['size_bytes']/2**20, 'x'.join(map(str, r['output_shape']))))"
done
