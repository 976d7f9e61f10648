#!/bin/bash
# The costs column of issue 33's table: each head bench/heads-city.sh trained (OUT_DIR/*.head.json)
# indexes the test split's database with `vgloc index --head` and `vgloc eval` scores the test
# queries, printing one row: head, dimension, test R@1/R@5 (the service's path, which must
# equal the trainer's own test scoring), extraction ms per image (backbone + head), head
# parameters and GFLOPs per image.
# Usage: bench/heads-eval.sh OUT_DIR [RUNTIME=tract]   (vgloc on PATH; DATA=folder as
#        bench/heads-city.sh).
set -uo pipefail
OUT=${1:?output folder}; RT=${2:-tract}
cd "$OUT"
DATA=${DATA:-city}
for head in *.head.json; do
  name=${head%.head.json}
  vgloc index --runtime "$RT" --model models/efficientnet-lite0.onnx --head "$head" \
    --database "$DATA/images/test" --out "$name.vgdb" > "$name.index.log" 2>&1 || { echo "$name: index failed"; continue; }
  vgloc eval --runtime "$RT" --db "$name.vgdb" --queries "$DATA/images/test" > "$name.eval" 2>&1 || { echo "$name: eval failed"; continue; }
  dim=$(grep -o 'dim [0-9]*' "$name.eval" | head -1 | cut -d' ' -f2)
  recall=$(grep -A1 'R@1' "$name.eval" | tail -1 | awk '{print $1 "/" $2}')
  ms=$(grep -o 'extraction [0-9.]* ms/image' "$name.eval" | cut -d' ' -f2)
  cost=$(grep '^head:' "$name.eval" | sed 's/head: //')
  printf '%s\t%s\t%s\t%s\t%s\n' "$name" "$dim" "$recall" "$ms" "$cost"
done
