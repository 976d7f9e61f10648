#!/usr/bin/env bash
# The HTTP contract checked by a client written by others: schemathesis (PyPI, pinned, in a
# venv) runs every phase (examples, coverage, fuzzing, stateful) and every check of
# openapi.yaml against real `vgloc serve` processes on 127.0.0.1, then promtool (from
# Debian's `prometheus` package) lints what /metrics exposes after that traffic.
#   run 1: a single-image database, a client without the admin token (admin routes: 401)
#   run 2: the same city with zone-less names, the client with the token (adds and
#          snapshots; the stateful phase sends each added image to /localize and checks
#          that it finds its row)
#   run 3: a sequence database (`mean`, 3 frames) with the token (/localize-seq answers)
# Each server is checked twice: first as an outsider with openapi.yaml alone (no hooks:
# binary fields are random bytes), then with tests/contract/hooks.py's real photos.
# Builds nothing: it uses target/release/vgloc from `cargo test --release`. The seed is
# fixed (SCHEMATHESIS_SEED overrides it) so that a failure can be replayed; about 2 minutes.
set -euo pipefail
cd "$(dirname "$0")/../.."
. .ci/lib.sh
need_vgloc
# Pinned in .ci/install.sh: schemathesis, and Pillow, which encodes the generated photos
# (tests/contract/hooks.py: JPEG, PNG and WebP); promtool from the Debian package, unpacked
# (installing it would start a Prometheus).
. .ci/install.sh
install_contract_tools
venv=$SCHEMATHESIS_VENV
promtool=$PROMTOOL
seed=${SCHEMATHESIS_SEED:-20261215}
examples=${SCHEMATHESIS_MAX_EXAMPLES:-100}
"$venv/bin/schemathesis" --version
"$promtool" --version | head -n 1

make_work

export VGLOC_LOG=warn
"$VGLOC" synth --out "$work/city" --places 20 --size 96 128 --seed 7 >/dev/null
"$VGLOC" models build tiny --out "$work/models" >/dev/null
index() {
    "$VGLOC" index --model "$work/models/tiny.onnx" --aggregator gem --resize 96 128 \
        --database "$work/city" --out "$@" >/dev/null
}
index "$work/image.vgdb"
# The same city under zone-less names (@east@north@@@@@..., pseudo-UTM metres, as datasets
# without a zone have): an add needs no utm_zone there, so the stateful phase's random adds
# succeed (201) and its links go on from them.
for split in database queries; do
    mkdir -p "$work/plain/images/test/$split"
    for f in "$work/city/images/test/$split"/*.jpg; do
        name=$(basename "$f" | awk -F@ 'BEGIN { OFS = "@" } { $4 = $5 = $6 = $7 = ""; print }')
        cp "$f" "$work/plain/images/test/$split/$name"
    done
done
"$VGLOC" index --model "$work/models/tiny.onnx" --aggregator gem --resize 96 128 \
    --database "$work/plain" --out "$work/plain.vgdb" >/dev/null
index "$work/seq.vgdb" --seq-len 3 --seq-order-field 7 --seq-max-gap 40 --seq-aggregator mean

# Every phase and every check (all are on by default; tests/contract/schemathesis.toml says
# where one is off, and why), with tests/contract/hooks.py's image bodies and its check that
# an added image is found. A failed run does not stop the others (each prints its failures
# with a curl line to replay them).
failed=()
run_schemathesis() { # name url config [schemathesis options...]
    local name=$1 url=$2 config=$3; shift 3
    local t0=$SECONDS
    echo "::: schemathesis ($name): seed $seed, at most $examples examples per operation"
    "$venv/bin/schemathesis" --config-file "$config" \
        run openapi.yaml --url "$url" --no-color --phases examples,coverage,fuzzing,stateful \
        --max-examples "$examples" --seed "$seed" --generation-database none \
        --request-timeout 30 "$@" || failed+=("schemathesis ($name)")
    echo "::: schemathesis ($name) took $((SECONDS - t0)) s"
}
contract() { # name url [schemathesis options...]
    local name=$1 url=$2; shift 2
    # As an outsider would, with openapi.yaml alone: no hooks, so every binary field gets
    # whatever the schema allows (random bytes: 415, the one status its configuration adds).
    run_schemathesis "$name, without hooks" "$url" tests/contract/schemathesis-no-hooks.toml "$@"
    SCHEMATHESIS_HOOKS=tests/contract/hooks.py VGLOC_CONTRACT_PHOTOS="$work/city/images/test/queries" \
        VGLOC_CONTRACT_REPORT="$work/hooks-report" \
        run_schemathesis "$name" "$url" tests/contract/schemathesis.toml "$@"
    curl -sf "$url/metrics" > "$work/metrics"
    if "$promtool" check metrics < "$work/metrics"; then
        echo "promtool ($name): $(grep -c '^# TYPE' "$work/metrics") metric families, clean"
    else
        failed+=("promtool ($name)")
    fi
}

# The admin token is configured on every server: "no token" is a client without it (401).
# (A server with none answers 403 admin_disabled, which schemathesis' check of a missing
# Authorization header does not allow; tests/server/server_admin.rs covers that answer.)
token=$(head -c 24 /dev/urandom | base64 | tr -d '/+=')
serve VGLOC_DB=image.vgdb VGLOC_UI_SERVE_IMAGES=true VGLOC_ADMIN_TOKEN="$token"
contract "image database, no token" "$url"
serve VGLOC_DB=plain.vgdb VGLOC_UI_SERVE_IMAGES=true VGLOC_ADMIN_TOKEN="$token" \
    VGLOC_SNAPSHOT_PATH="$work/snapshot.vgdb"
contract "zone-less image database, admin token" "$url" --header "Authorization: Bearer $token"
# The stateful phase must have added images and found them, or this run proved nothing.
read -r _ found < "$work/hooks-report"
[ "$found" -gt 0 ] || failed+=("no added image was sent to /localize (FindTheAddedImage link)")
serve VGLOC_DB=seq.vgdb VGLOC_UI_SERVE_IMAGES=true VGLOC_ADMIN_TOKEN="$token"
contract "sequence database, admin token" "$url" --header "Authorization: Bearer $token"

if [ ${#failed[@]} -gt 0 ]; then
    printf 'failed: %s\n' "${failed[@]}"
    exit 1
fi
echo "schemathesis $SCHEMATHESIS_VERSION: 0 failures in 6 runs (3 servers, with and without hooks); promtool clean"
