#!/usr/bin/env bash
# The README's pictures, docs/ui-single.png and docs/ui-sequence.png, made with the demo's
# best model on the city: EfficientNet-Lite0 + the NetVLAD-64 head that `vgloc demo` trains
# (its files in DEMO, default runs/demo; run the demo first). Real `vgloc serve` processes on
# 127.0.0.1, Debian's chromium driven by tests/browser/page.mjs (which also checks the page
# against the API), nothing from the network.
#
#   bash docs/make-pictures.sh [DEMO]        # MODEL=... if the demo ran with another --models
#
# The single-image picture shows the first test query (in name order) whose estimate lies
# within 25 m of its true position, and says which one it took and how many it passed over;
# the sequence picture, the first three frames of the first test route, with CAT over the
# trained head's descriptors.
set -euo pipefail
cd "$(dirname "$0")/.."
. .ci/lib.sh
need_vgloc
demo=${1:-runs/demo}
db=$demo/effnet-lite0netvlad-64trained.vgdb
head=$demo/netvlad.head.json
city=$demo/city
[ -f "$db" ] && [ -f "$head" ] || { echo "no $db or $head: run \`vgloc demo --out $demo\` first"; exit 1; }
command -v chromium >/dev/null && command -v node >/dev/null ||
    { echo "needs chromium and node (Debian: chromium nodejs npm)"; exit 1; }
(cd tests/browser && npm ci --no-audit --no-fund --loglevel=error)
make_work
# The demo recorded its images relative to the repository root: serve from there, so that
# the page's thumbnails (GET /v1/images/{id}) find them.
SERVE_DIR=$PWD
export VGLOC_LOG=warn
# The backbone the demo imported (`vgloc demo --models`, default models/).
model=${MODEL:-models/efficientnet-lite0.onnx}

queries=$city/images/test/queries
serve VGLOC_DB="$db" VGLOC_UI_SERVE_IMAGES=true
query="" skipped=0
for f in $(ls "$queries" | sort); do
    # The estimate's error is what the page shows: `error_m` of the API's answer.
    err=$(curl -sf -F "image=@$queries/$f" "$url/localize?k=5" |
        python3 -c 'import json, sys
v = json.load(sys.stdin); e = v.get("estimate") or {}
t = sys.argv[1].split("@")
print(((e["utm_east"] - float(t[1])) ** 2 + (e["utm_north"] - float(t[2])) ** 2) ** 0.5)' "$f")
    if python3 -c "import sys; sys.exit(0 if float('$err') <= 25 else 1)"; then
        query=$f; break
    fi
    skipped=$((skipped + 1))
done
[ -n "$query" ] || { echo "no test query is localized within 25 m"; exit 1; }
echo "single: $query (error $(printf %.1f "$err") m; $skipped earlier queries were farther)"
node tests/browser/page.mjs single "$url/" "$queries/$query" docs/ui-single.png

"$VGLOC" index --model "$model" --head "$head" --resize 240 320 --database "$city" \
    --out "$work/seq.vgdb" --seq-len 3 --seq-order-field 7 --seq-max-gap 40 \
    --seq-aggregator cat >/dev/null
mapfile -t frames < <(ls "$queries" | grep -E '@p000[123]q0@' | sort -t@ -k8)
serve VGLOC_DB="$work/seq.vgdb"
node tests/browser/page.mjs sequence "$url/" "${frames[@]/#/$queries/}" docs/ui-sequence.png
echo "wrote docs/ui-single.png and docs/ui-sequence.png"
