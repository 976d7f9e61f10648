#!/usr/bin/env bash
# The web page in a real browser: Debian's chromium, driven by playwright-core
# (tests/browser/page.mjs), against two real `vgloc serve` on 127.0.0.1 (a single-image
# database with [ui] serve_images on, a cat sequence database with it off). Builds nothing:
# it uses target/release/vgloc from `cargo test --release`. Its screenshots stay in the
# scratch folder: the README's pictures come from docs/make-pictures.sh (the demo's model).
set -euo pipefail
cd "$(dirname "$0")/../.."
. .ci/lib.sh
need_vgloc

. .ci/install.sh
install_browser
chromium --version 2>/dev/null

make_work

export VGLOC_LOG=warn
"$VGLOC" synth --out "$work/city" --places 30 --size 192 256 --seed 7 >/dev/null
"$VGLOC" models build tiny --out "$work/models" >/dev/null
"$VGLOC" index --model "$work/models/tiny.onnx" --aggregator gem --resize 96 128 \
    --database "$work/city" --out "$work/city.vgdb" >/dev/null
"$VGLOC" index --model "$work/models/tiny.onnx" --aggregator gem --resize 96 128 \
    --database "$work/city" --out "$work/city-cat.vgdb" \
    --seq-len 3 --seq-order-field 7 --seq-max-gap 40 --seq-aggregator cat >/dev/null

queries=$work/city/images/test/queries
query=$(ls "$queries" | head -n 1)
mapfile -t frames < <(ls "$queries" | grep -E '@p000[123]q0@' | sort -t@ -k8)

serve VGLOC_DB="$work/city.vgdb" VGLOC_UI_SERVE_IMAGES=true
node tests/browser/page.mjs single "$url/" "$queries/$query" "$work/ui-single.png"
serve VGLOC_DB="$work/city-cat.vgdb"
node tests/browser/page.mjs sequence "$url/" "${frames[@]/#/$queries/}" "$work/ui-sequence.png"
# Tiles: the browser answers http://127.0.0.1:9/tiles/... itself (nothing leaves the machine).
serve VGLOC_DB="$work/city.vgdb" VGLOC_UI_TILE_URL='http://127.0.0.1:9/tiles/{z}/{x}/{y}.png' \
    VGLOC_UI_TILE_ATTRIBUTION='test tiles'
node tests/browser/page.mjs tiles "$url/" "$queries/$query" "$work/ui-tiles.png"
