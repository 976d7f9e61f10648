# Shared by the checks that run real servers (.ci/checks.d/50-schemathesis.sh,
# 60-browser.sh); sourced, not run. The caller has `set -euo pipefail` and is in the
# repository root.

# The release binary `cargo test --release` built: sets $VGLOC.
need_vgloc() {
    VGLOC=$PWD/target/release/vgloc
    [ -x "$VGLOC" ] || { echo "no $VGLOC: run cargo test --release (or cargo build --release) first"; exit 1; }
}

# A scratch folder ($work) removed on exit, with every server started by `serve` stopped.
make_work() {
    work=$(mktemp -d)
    pids=()
    trap _ci_cleanup EXIT
}
_ci_cleanup() {
    for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; done
    for p in "${pids[@]}"; do wait "$p" 2>/dev/null || true; done
    rm -rf "$work"
}

# Starts `vgloc serve` on a free loopback port in $work (or $SERVE_DIR) with the extra
# environment "$@";
# sets $url once /readyz answers, prints the server's log and fails if it never does.
serve() {
    local log
    log=$(mktemp "$work/serve-XXXX.log")
    (cd "${SERVE_DIR:-$work}" && exec env "$@" "$VGLOC" serve --bind 127.0.0.1:0) >"$log" 2>&1 &
    pids+=($!)
    for _ in $(seq 300); do
        url=$(sed -n 's/^listening on //p' "$log")
        [ -n "$url" ] && curl -sf "$url/readyz" >/dev/null && return 0
        sleep 0.1
    done
    cat "$log"; return 1
}
