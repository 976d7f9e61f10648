#!/bin/bash
# Issue 33's table: the heads people train today (SALAD, BoQ, MixVPR, Conv-AP, CosPlace's
# GeM-FC) beside NetVLAD-64 on the synthetic city of bench/train.sh (Lite0 ImageNet, cut at
# the 112-channel stride-16 stage, 240×320), each trained with the triplet loss and with the
# multi-similarity loss over place batches, on the frozen backbone; with LAST_STAGE=1 also
# with the last stage fine-tuned. Every run: 3 epochs of 1000 queries (the city's 200
# training queries once per epoch), tract; the trainer scores the untrained start and the
# trained head on the test split.
# Usage: bench/heads-city.sh OUT_DIR [HEAD...]   (vgloc on PATH; heads: netvlad salad boq
#        mixvpr convap gemfc; default all). Each run's log is OUT_DIR/NAME.out; a summary
#        line per run goes to OUT_DIR/summary.tsv. DATA=FOLDER trains on another dataset
#        with train/val/test splits instead of the city (relative to OUT_DIR; the corridor's
#        stretches: bench/corridor-splits.sh OUT_DIR/corsplit, then DATA=corsplit). RUNS=
#        "NAME..." (e.g. boq-ms-ft) runs only those of the runs the heads would make.
set -uo pipefail
OUT=${1:?output folder}; shift
HEADS=${*:-netvlad salad boq mixvpr convap gemfc}
mkdir -p "$OUT"; cd "$OUT"
DATA=${DATA:-city}
[ "$DATA" != city ] || [ -f city/synth.json ] || vgloc synth --out city --splits train,val,test --places 200 --size 240 320
[ -f models/efficientnet-lite0.onnx ] || vgloc models import efficientnet-lite0 --out models --resize 240 320
M="--runtime tract --model models/efficientnet-lite0.onnx --dataset $DATA --epochs-num 3 --queries-per-epoch 1000"
# Multi-similarity: 8 places × 4 images per step (25 steps an epoch).
MS="--loss multi-similarity --train-batch-size 8 --images-per-place 4"
args() {
  case $1 in
    netvlad) echo "--aggregator netvlad" ;;
    # The papers' sizes where the city's 15×20 maps allow them; BoQ at 128 projection
    # channels (2 heads): at its 512 a step takes minutes on 2 cores.
    salad) echo "--aggregator salad --lr 1e-4" ;;
    boq) echo "--aggregator boq --boq-proj-channels 128 --boq-queries 32 --boq-rows 32 --lr 1e-4" ;;
    mixvpr) echo "--aggregator mixvpr --lr 1e-4" ;;
    convap) echo "--aggregator convap --out-channels 512 --convap-cells 2 2 --lr 1e-4" ;;
    gemfc) echo "--aggregator gem --fc-dim 112 --lr 1e-4" ;;
  esac
}
run() {
  name=$1; shift
  # RUNS="boq-ms-ft salad-triplet ..." runs only the runs named (the others are kept).
  case " ${RUNS:-$name} " in *" $name "*) ;; *) return ;; esac
  start=$(date +%s)
  vgloc train $M --out $name.head.json "$@" > $name.out 2> $name.err
  rc=$?
  secs=$(( $(date +%s) - start ))
  printf '%s\t%s\t%s\t%s\t%s\n' "$DATA" "$name" "$rc" "$secs" "$(grep -E 'test' $name.out | tail -2 | tr '\n' ' ')" | tee -a summary.tsv
}
for h in $HEADS; do
  run $h-triplet $(args $h)
  run $h-ms $(args $h) $MS
  if [ "${LAST_STAGE:-0}" = 1 ]; then
    run $h-triplet-ft $(args $h) --train-backbone last-stage
    run $h-ms-ft $(args $h) $MS --train-backbone last-stage
  fi
done
