#!/usr/bin/env bash
# The backbone benchmarks of BENCHMARKS.md ("Backbones: tract vs onnxruntime"): inference
# speed of EfficientNet-Lite0 (imported) and ResNet-18 conv4 (random weights: the speed does
# not depend on them) with vgloc on tract, vgloc on onnxruntime and Python onnxruntime side
# by side, same ONNX file, input, batch, threads and timing loop, interleaved $ROUNDS times
# (a shared machine slows them alike), plus each vgloc runtime's throughput layout (THREADS
# single-threaded runs at once) and the largest difference of each output from tract's.
#
#   bench/backbones.sh [WORK_DIR]   (default runs/backbones; THREADS=2, MIN_TIME=2, ROUNDS=3)
#
# RUNTIME=onnxruntime PARALLEL=0 times vgloc's onnxruntime against Python's alone (the
# "within 1.1×" check, more rounds in the same time).
set -euo pipefail
cd "$(dirname "$0")/.."
W=${1:-runs/backbones}
T=${THREADS:-2}
MIN=${MIN_TIME:-2}
ROUNDS=${ROUNDS:-3}
RUNTIME=${RUNTIME:-auto}
PAR=--parallel
[ "${PARALLEL:-1}" = 1 ] || PAR=
PY=.venv-bench/bin/python
[ -x "$PY" ] || python3 -m venv .venv-bench
"$PY" -c "import onnxruntime, numpy" 2>/dev/null || "$PY" -m pip install -q onnxruntime numpy
cargo build --release --bin vgloc
V=target/release/vgloc
$V runtime info | grep -q onnxruntime || $V runtime install onnxruntime
[ -f models/efficientnet-lite0.onnx ] || $V models import efficientnet-lite0 --out models
[ -f models/resnet18-conv4.onnx ] || $V models build resnet18-conv4 --out models

mkdir -p "$W"
for m in efficientnet-lite0 resnet18-conv4; do
  for size in "480 640 1" "120 160 8"; do
    set -- $size
    $V --threads "$T" bench extract --model "models/$m.onnx" --resize "$1" "$2" --batch "$3" \
      --min-time "$MIN" --rounds "$ROUNDS" --runtime "$RUNTIME" $PAR --compare-onnxruntime --python "$PY" \
      --json "$W/$m-$1x$2-b$3.json" \
      | tee "$W/$m-$1x$2-b$3.txt"
  done
done
