#!/bin/bash
# Reruns the training and sequence-training figures that a change to the engine must keep
# to the last digit (BENCHMARKS.md, "The same figures after the layer restructuring"): the
# city and Lite0 of bench/train.sh, NetVLAD, CRN, GeM + FC, SeqVLAD, non-local 2d, fc, and
# with VGLOC_ORT_LIB set the fine-tuned last stage on onnxruntime.
# Usage: bench/train-check.sh OUT_DIR   (vgloc on PATH); each run's last lines are printed.
set -uo pipefail
OUT=${1:?output folder}
mkdir -p "$OUT"; cd "$OUT"
[ -f city/synth.json ] || vgloc synth --out city --splits train,val,test --places 200 --size 240 320
[ -f models/efficientnet-lite0.onnx ] || vgloc models import efficientnet-lite0 --out models --resize 240 320
M="--model models/efficientnet-lite0.onnx --dataset city"
C="--epochs-num 3 --queries-per-epoch 1000"
S="--seq-len 3 --seq-order-field 7 --seq-max-gap 40 --epochs-num 3 --queries-per-epoch 1000"
run() { n=$1; shift; vgloc train $M --out $n.head.json "$@" > $n.out 2> $n.err; echo "== $n"; tail -2 $n.out; }
run nv --runtime tract $C --aggregator netvlad
run crn --runtime tract $C --aggregator crn
run seqvlad --runtime tract $S --aggregator netvlad
run fc --runtime tract $S --aggregator netvlad --clusters 8 --seq-aggregator fc --seq-lr 1e-5
run nl2d --runtime tract $S --aggregator netvlad --seq-nonlocal 2d
run gemfc --runtime tract --queries-per-epoch 1000 --aggregator gem --fc-dim 112
if [ -n "${VGLOC_ORT_LIB:-}" ]; then
  run ft --runtime onnxruntime $C --aggregator netvlad --train-backbone last-stage
fi
