#!/bin/bash
# Data augmentation (BENCHMARKS.md "Training", like the thesis's Figure 4.3): head-only
# NetVLAD-64 on the synthetic city (EfficientNet-Lite0 at 240×320, 3 epochs of 1000 queries),
# each transform alone at one strength, then the test split's R@1 / R@5 and the epoch cost.
# Usage: bench/augment.sh OUT_DIR   (vgloc on PATH; OUT_DIR as bench/train.sh makes it)
set -euo pipefail
OUT=${1:?output folder}
mkdir -p "$OUT"; cd "$OUT"
[ -f city/synth.json ] || vgloc synth --out city --splits train,val,test --places 200 --size 240 320
[ -f models/efficientnet-lite0.onnx ] || vgloc models import efficientnet-lite0 --out models --resize 240 320
for spec in none brightness=0.5 contrast=0.5 saturation=0.5 hue=0.2 perspective=0.5 crop=0.4 \
    rotation=15 hflip=0.5; do
  name=aug-${spec//=/}
  extra=(); [ "$spec" = none ] || extra=(--augment "$spec")
  vgloc train --model models/efficientnet-lite0.onnx --dataset city --aggregator netvlad \
    --epochs-num 3 --queries-per-epoch 1000 --out "$name.head.json" "${extra[@]}" > "$name.out" 2> "$name.err"
  test=$(grep -o 'initial, [0-9./]* trained' "$name.out" | cut -d' ' -f2)
  secs=$(grep -o '"seconds":[0-9.]*' "$name.head.json.log.jsonl" | cut -d: -f2 | paste -sd+ | bc)
  aug=$(grep -o '"augment_seconds":[0-9.]*' "$name.head.json.log.jsonl" | cut -d: -f2 | paste -sd+ | bc)
  printf '%-16s test R@1/R@5 %-10s 3 epochs %6.1f s (augmenting %5.1f s)\n' "$spec" "$test" "$secs" "$aug"
done
