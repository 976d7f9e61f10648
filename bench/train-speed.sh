#!/bin/bash
# The training engine against PyTorch CPU, side by side (BENCHMARKS.md "Training"): one
# optimiser step over the default batch (4 triplets × 12 maps: query, positive, 10
# negatives) through the fine-tuned tail and a NetVLAD-64 head, and forward-only descriptors
# (mining, validation), on random maps of the model's cut, same threads, rounds interleaved.
# An epoch of the city run (bench/train.sh: 200 training queries → 50 steps, and about 920
# maps described for mining and validation) is estimated from both: STEPS × step +
# MAPS × per-map.
# Usage: bench/train-speed.sh MODEL.onnx [PYTHON] [ROUNDS]
#   (vgloc on PATH; PYTHON has torch and onnx, default $VGLOC_TORCH_PYTHON or python3)
#   STEPS=50 MAPS=920 change the epoch's make-up.
set -euo pipefail
M=${1:?model}; PY=${2:-${VGLOC_TORCH_PYTHON:-python3}}; ROUNDS=${3:-3}
HERE=$(dirname "$(realpath "$0")")
"$PY" -c 'import torch, onnx' || { echo "SKIP: $PY has no torch/onnx"; exit 0; }
STEPS=${STEPS:-50}; MAPS=${MAPS:-920}
printf '%-6s %12s %12s %7s %14s %14s %7s %12s %12s %7s\n' round "vgloc step" "torch step" ratio \
  "vgloc ms/map" "torch ms/map" ratio "vgloc epoch" "torch epoch" ratio
for r in $(seq "$ROUNDS"); do
  v=$(vgloc bench train --model "$M" --aggregator netvlad --clusters 64)
  read -r from c h w threads < <(python3 -c \
    'import json,sys; d=json.loads(sys.argv[1]); print(d["from"], *d["cut"], d["threads"])' "$v")
  t=$("$PY" "$HERE/train_speed.py" --model "$M" --from "$from" --cut "$c" "$h" "$w" \
    --threads "$threads" 2>/dev/null)
  python3 - "$r" "$v" "$t" "$STEPS" "$MAPS" <<'PY'
import json, sys
r, v, t = sys.argv[1], json.loads(sys.argv[2]), json.loads(sys.argv[3])
steps, maps = int(sys.argv[4]), int(sys.argv[5])
ev, et = (steps * d["step_s"] + maps * d["describe_s_per_map"] for d in (v, t))
assert v["params"] == t["params"], (v["params"], t["params"])
print(f'{r:<6} {v["step_s"]:11.3f}s {t["step_s"]:11.3f}s {v["step_s"] / t["step_s"]:6.2f}x '
      f'{1e3 * v["describe_s_per_map"]:14.2f} {1e3 * t["describe_s_per_map"]:14.2f} '
      f'{v["describe_s_per_map"] / t["describe_s_per_map"]:6.2f}x '
      f'{ev:11.1f}s {et:11.1f}s {ev / et:6.2f}x')
PY
done
echo "cut ${c}x${h}x${w} from $from, $threads threads; ratios are vgloc / PyTorch (below 1: vgloc faster)"
