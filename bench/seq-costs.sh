#!/usr/bin/env bash
# Thesis Tables 6.7 / 6.8 on this machine (issue #24): for each sequence model at F = 3 and 7,
#   - the descriptor dimension,
#   - extraction ms per query sequence (`vgloc eval` on a small synthetic city: decoding,
#     the backbone over the frames or one clip per window, the aggregator and the sequence
#     layer; windows overlap, so eval describes a frame once for several sequences) and an
#     upper bound of what one sequence alone costs (that × query windows / query frames ×
#     F: F frames, the aggregator counted F times too),
#   - matching ms per query against 10^5 database sequences (exact search: `vgloc bench
#     index --spec Flat` on random unit descriptors of that dimension, 100 queries; where
#     10^5 rows would pass 4 GB, 10^4 rows and the time × 10, marked),
#   - training memory per triplet (`vgloc bench train --train-batch-size 1`: one query, one
#     positive and 10 negative sequences; the steps' peak resident memory above what the
#     process held before them), on the frozen backbone's maps (what `vgloc train` does by
#     default) and with Lite0's last stage fine-tuned.
# The transformer backbones (ViT, TimeSformer, CCT) have no training graph in vgloc: no memory column.
# Usage: bench/seq-costs.sh [WORK_DIR] [FRAMES...]   (default runs/seq-costs, 3 7; needs
# numpy: .venv-bench/bin/python if present). Prints a Markdown table per F.
set -euo pipefail
cd "$(dirname "$0")/.."
work=${1:-runs/seq-costs}
shift || true
frames=("${@:-3 7}")
read -r -a frames <<<"${frames[*]}"
py=python3
[ -x .venv-bench/bin/python ] && py=$PWD/.venv-bench/bin/python
cargo build --release -q
vg=$PWD/target/release/vgloc
mkdir -p "$work"
cd "$work"
[ -f models/efficientnet-lite0.onnx ] || $vg models import efficientnet-lite0 --out models --resize 240 320
[ -f models/vit-b16.onnx ] || $vg models build vit-b16 --out models >/dev/null
[ -f models/cct-14-7x2.onnx ] || $vg models build cct-14-7x2 --out models >/dev/null
[ -d cct384 ] || $vg models build cct-14-7x2 --size 384 --out cct384 >/dev/null
[ -d city/images/train ] || $vg synth --out city --splits train,val,test --places 24 --size 240 320 >/dev/null 2>&1
lite=models/efficientnet-lite0.onnx
q() { $py -c "import json,sys; r=json.load(open('$1')); print($2)"; }

# Matching: ms per query against 10^5 (or 10^4 × 10) random unit rows of dimension $1.
matching() {
  local d=$1 rows=100000 scale=1
  if [ $((d * 100000 * 4)) -gt 4000000000 ]; then rows=10000 scale=10; fi
  $py - "$d" "$rows" <<'EOF'
import sys, numpy as np
d, n = int(sys.argv[1]), int(sys.argv[2])
rng = np.random.default_rng(0)
def unit(m):
    out = np.lib.format.open_memmap(f"m{m}.npy", mode="w+", dtype=np.float32, shape=(m, d))
    for s in range(0, m, 5000):
        x = rng.standard_normal((min(5000, m - s), d), dtype=np.float32)
        out[s:s + len(x)] = x / np.linalg.norm(x, axis=1, keepdims=True)
    out.flush()
unit(n); unit(100)
import os; os.replace(f"m{n}.npy", "db.npy"); os.replace("m100.npy", "q.npy")
EOF
  $vg bench index --database db.npy --queries q.npy --spec Flat --membw-mib 0 --json m.json >/dev/null 2>&1
  local ms
  ms=$(q m.json "[r for r in (r if isinstance(r, list) else r['rows']) if r['engine']=='vgloc'][0]['ms_per_query'] * $scale")
  rm -f db.npy q.npy
  if [ "$scale" = 10 ]; then printf '%.1f (10⁴ × 10)' "$ms"; else printf '%.1f' "$ms"; fi
}

# Training memory per triplet, MB: bench train's step peak, frozen backbone and last stage.
memory() {
  local f=$1; shift
  local a b
  a=$($vg bench train --model $lite --train-backbone none --seq-len "$f" "$@" \
      --train-batch-size 1 --steps 2 --describe 4 2>/dev/null | $py -c "import json,sys; print('%.0f' % json.load(sys.stdin)['step_peak_mb'])")
  b=$($vg bench train --model $lite --train-backbone last-stage --seq-len "$f" "$@" \
      --train-batch-size 1 --steps 2 --describe 4 2>/dev/null | $py -c "import json,sys; print('%.0f' % json.load(sys.stdin)['step_peak_mb'])")
  echo "$a | $b"
}

for f in "${frames[@]}"; do
  W=(--seq-len "$f" --seq-order-field 7 --seq-max-gap 40)
  [ -f "models/timesformer-f$f.onnx" ] || { $vg models build timesformer-b16 --frames "$f" --out "ts$f" >/dev/null &&
    mv "ts$f/timesformer-b16.onnx" "models/timesformer-f$f.onnx" && mv "ts$f/timesformer-b16.json" "models/timesformer-f$f.json"; }
  # The trained layers' heads (one short epoch: what they cost does not depend on training).
  T=(--dataset city "${W[@]}" --epochs-num 1 --queries-per-epoch 8 --cache-refresh-rate 8 --no-test --negs-num-per-query 2)
  for spec in "nl2d:--aggregator netvlad --seq-nonlocal 2d" "nl3d:--aggregator netvlad --seq-nonlocal 3d" \
              "fc:--aggregator netvlad --clusters 8 --seq-aggregator fc" \
              "tr:--aggregator netvlad --clusters 8 --seq-aggregator transformer --seq-blocks 2 --seq-ff 896" \
              "trgem:--aggregator gem --seq-aggregator transformer"; do
    name=${spec%%:*}
    # shellcheck disable=SC2086
    [ -f "$name-$f.head.json" ] || $vg train --model $lite "${T[@]}" ${spec#*:} --out "$name-$f.head.json" >train.log 2>&1 ||
      { grep -m1 error train.log; exit 1; }
  done
  echo
  echo "F = $f"
  echo
  echo "| model | dim | extraction ms/query seq (windows share frames) | one sequence alone, ms (upper bound) | matching ms (10⁵ db) | inference ms (alone + matching) | train MB/triplet, frozen backbone | train MB/triplet, last stage fine-tuned |"
  echo "|---|---:|---:|---:|---:|---:|---:|---:|"
  rows=(
    "Lite0 - GeM - CAT|$lite|--aggregator gem --seq-aggregator cat|--aggregator gem --seq-aggregator cat"
    "Lite0 - NetVLAD - CAT|$lite|--aggregator netvlad --seq-aggregator cat|--aggregator netvlad --seq-aggregator cat"
    "Lite0 - SeqVLAD|$lite|--aggregator netvlad --seq-aggregator seqvlad|--aggregator netvlad"
    "Lite0 - NL 2D - SeqVLAD|$lite|--head nl2d-$f.head.json|--aggregator netvlad --seq-nonlocal 2d"
    "Lite0 - NL 3D - SeqVLAD|$lite|--head nl3d-$f.head.json|--aggregator netvlad --seq-nonlocal 3d"
    "Lite0 - NetVLAD-8 - FC|$lite|--head fc-$f.head.json|--aggregator netvlad --clusters 8 --seq-aggregator fc"
    "Lite0 - NetVLAD-8 - Transformer 2×16|$lite|--head tr-$f.head.json|--aggregator netvlad --clusters 8 --seq-aggregator transformer --seq-blocks 2 --seq-ff 896"
    "Lite0 - GeM - Transformer 6×16|$lite|--head trgem-$f.head.json|--aggregator gem --seq-aggregator transformer"
    "ViT-B/16 - GeM - CAT|models/vit-b16.onnx|--aggregator gem --seq-aggregator cat|"
    "TimeSformer-B|models/timesformer-f$f.onnx||"
    "CCT-224 - SeqVLAD|models/cct-14-7x2.onnx|--aggregator netvlad --seq-aggregator seqvlad|"
    "CCT-384 - SeqVLAD|cct384/cct-14-7x2.onnx|--aggregator netvlad --seq-aggregator seqvlad|"
  )
  for row in "${rows[@]}"; do
    IFS='|' read -r name model iflags tflags <<<"$row"
    # shellcheck disable=SC2086
    if ! { $vg index --model "$model" $iflags --database city "${W[@]}" --out s.vgdb &&
           $vg eval --db s.vgdb --queries city "${W[@]}" --json e.json; } >row.log 2>&1; then
      echo "| $name | failed: $(grep -m1 error row.log) |"
      continue
    fi
    dim=$(q e.json "r['descriptor_dim']")
    ext=$(q e.json "'%.1f' % r['extraction_ms_per_query']")
    # eval describes each frame once and windows overlap by F - 1 frames; one sequence on
    # its own costs F frames (a whole-clip model runs each window whole either way). Scaling the
    # whole per-window time counts the aggregator F times: an upper bound.
    nq=$(q e.json "r['num_queries']")
    nf=$(find city/images/test/queries -name '*.jpg' | wc -l)
    case $name in
      TimeSformer*) alone=$ext ;;
      *) alone=$($py -c "print('%.0f' % ($ext * $nq / $nf * $f))") ;;
    esac
    mat=$(matching "$dim")
    inf=$($py -c "print('%.0f' % ($alone + float('${mat%% *}')))")
    mem="– | –"
    # shellcheck disable=SC2086
    [ -n "$tflags" ] && mem=$(memory "$f" $tflags)
    echo "| $name | $dim | $ext | $alone | $mat | $inf | $mem |"
  done
done
