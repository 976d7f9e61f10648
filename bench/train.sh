#!/bin/bash
# Training benchmarks (BENCHMARKS.md, "Training"): the synthetic city with train/val/test
# districts at 240×320, EfficientNet-Lite0 (ImageNet, cut at the 112-channel stride-16 stage),
# 3 epochs of 1000 queries each (one mining loop of the 200 training queries per epoch), then
# the heads on the city's test split and on the real corridor set (transfer check), and
# training on the corridor's own train/val/test stretches (bench/corridor-splits.sh).
# Usage: bench/train.sh OUT_DIR [CORRIDOR_ROOT]   (vgloc on PATH)
set -euo pipefail
OUT=${1:?output folder}; COR=${2:-../shared/data/corridor/derived_gmberton_pseudo_utm}
HERE=$(dirname "$(realpath "$0")"); COR=$(realpath "$COR")
mkdir -p "$OUT"; cd "$OUT"
[ -f city/synth.json ] || vgloc synth --out city --splits train,val,test --places 200 --size 240 320
[ -f models/efficientnet-lite0.onnx ] || vgloc models import efficientnet-lite0 --out models --resize 240 320
M=models/efficientnet-lite0.onnx
C="--epochs-num 3 --queries-per-epoch 1000"
run() { name=$1; shift; /usr/bin/time -f "$name wall %e s" nice -n 5 vgloc train --model $M --dataset city --out $name.head.json $C "$@" > $name.out 2> $name.err; tail -1 $name.err >> times.txt; }
run nv --aggregator netvlad
run gem --aggregator gem
# GeM + FC with every default (identity FC start, lr 1e-4, early stop on val R@5).
C="--queries-per-epoch 1000" run gemfc --aggregator gem --fc-dim 112
run nv-full --aggregator netvlad --mining full
run nv-random --aggregator netvlad --mining random
run nv-neg2 --aggregator netvlad --negs-num-per-query 2
run nv-neg5 --aggregator netvlad --negs-num-per-query 5
# Baselines as `vgloc index` fits them (k-means on the test database), and the trained heads.
for db in city:"$PWD/city" corridor:"$COR"; do
  n=${db%%:*}; d=${db#*:}
  nice -n 5 vgloc index --model $M --aggregator netvlad --database "$d" --out $n-kmeans.vgdb
  nice -n 5 vgloc index --model $M --head nv.head.json --database "$d" --out $n-nv.vgdb
  nice -n 5 vgloc index --model $M --aggregator gem --database "$d" --out $n-gem.vgdb
  nice -n 5 vgloc index --model $M --head gem.head.json --database "$d" --out $n-gemt.vgdb
  for v in kmeans nv gem gemt; do nice -n 5 vgloc eval --db $n-$v.vgdb --queries "$d" > $n-$v.eval; done
done
# Training on the real set itself: the corridor cut into train / val / test stretches.
"$HERE/corridor-splits.sh" corsplit "$COR"
for a in "netvlad" "gem" "gem --fc-dim 112"; do
  n=cor-$(tr -d ' -' <<<"$a")
  nice -n 5 vgloc train --model $M --dataset corsplit --aggregator $a --queries-per-epoch 1000 \
    --out $n.head.json > $n.out 2> $n.err
done
