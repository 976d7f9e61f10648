#!/bin/bash
# Issue 34's cost table: the backbones of today's methods at the size each method evaluates
# at, timed by `vgloc bench extract` on tract and on onnxruntime and by PyTorch on the CPU
# (bench/torch_backbones.py: the original DINOv2 code, torchvision's ResNet-50), 2 threads
# each, in ROUNDS (default 3) rounds of each engine in turn on the same machine; peak RSS of each process (/usr/bin/time);
# each method's head (parameters, FLOPs, dimension) from `vgloc eval`'s cost report on a
# 2-image database at that size. Random weights: speed and cost do not depend on them.
# Usage: DINOV2=CHECKOUT TORCH_PYTHON=PY bench/methods-costs.sh OUT_DIR   (vgloc on PATH;
#        PY has torch and, on its path, torchvision). Writes OUT_DIR/costs.md.
set -euo pipefail
OUT=${1:?output folder}
DINOV2=${DINOV2:?a checkout of facebookresearch/dinov2}
PY=${TORCH_PYTHON:-python3}
here=$(cd "$(dirname "$0")" && pwd)
mkdir -p "$OUT"; cd "$OUT"
[ -f city/synth.json ] || vgloc synth --out city --places 3 --size 480 640 --seed 5 >/dev/null
# The database and queries of the head's cost run: 2 + 1 images.
mkdir -p small/db small/q
ls city/images/test/database/*.jpg | head -2 | xargs -I{} cp {} small/db/
ls city/images/test/queries/*.jpg | head -1 | xargs -I{} cp {} small/q/

ROUNDS=${ROUNDS:-3}
backbone() { # ARCH H W: ROUNDS rounds, each engine once per round in turn, so that a busy
  # machine slows them alike; the table takes each engine's median over the rounds.
  local arch=$1 h=$2 w=$3 name=$1-$2x$3
  [ -f "models/$name/$arch.onnx" ] || vgloc models build "$arch" --out "models/$name" --resize "$h" "$w" >/dev/null
  vgloc models info "models/$name/$arch.onnx" --json > "$name.info.json"
  for r in $(seq "$ROUNDS"); do
    for rt in tract onnxruntime; do
      [ -f "$name.$rt.r$r.json" ] && continue
      /usr/bin/time -f '%M' -o "$name.$rt.r$r.rss" vgloc bench extract --threads 2 --runtime "$rt" \
        --model "models/$name/$arch.onnx" --min-time 3 --json "$name.$rt.r$r.json" > "$name.$rt.r$r.out"
    done
    [ -f "$name.torch.r$r.json" ] ||
      "$PY" "$here/torch_backbones.py" --arch "$arch" --size "$h" "$w" --dinov2 "$DINOV2" \
        --threads 2 --min-time 3 2>/dev/null > "$name.torch.r$r.json"
  done
}
head_cost() { # METHOD ARCH-HxW AGGREGATOR-FLAGS...
  local method=$1 name=$2; shift 2
  local arch=${name%-*}
  [ -f "$method.eval.json" ] ||
    vgloc eval --threads 2 --model "models/$name/$arch.onnx" --database small/db --queries small/q "$@" \
      --json "$method.eval.json" > "$method.eval.out" 2>&1
}

backbone dinov2-vitb14 322 322
backbone resnet50-conv4 384 384
backbone resnet50-conv4 320 320
backbone resnet50-conv5 480 640
head_cost megaloc dinov2-vitb14-322x322 --aggregator salad --clusters 64 --salad-cluster-dim 256 --salad-token-dim 256 --salad-out-dim 8448
head_cost salad dinov2-vitb14-322x322 --aggregator salad --clusters 64 --salad-cluster-dim 128 --salad-token-dim 256
head_cost boq-dinov2 dinov2-vitb14-322x322 --aggregator boq --boq-proj-channels 384 --boq-queries 64 --boq-layers 2 --boq-rows 32
head_cost boq-resnet50 resnet50-conv4-384x384 --aggregator boq --boq-proj-channels 512 --boq-queries 64 --boq-layers 2 --boq-rows 32
head_cost mixvpr resnet50-conv4-320x320 --aggregator mixvpr --out-channels 1024 --mixvpr-rows 4
head_cost cosplace resnet50-conv5-480x640 --aggregator gem
"$PY" "$here/methods_costs_table.py" . | tee costs.md
