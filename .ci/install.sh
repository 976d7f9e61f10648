# What the setup steps and the checks install, one function each, idempotent (a second
# call finds it installed and returns at once). Sourced, not run: by the scripts that use
# each tool, and by `.ci/run`'s prefetch, which runs them all in the background while the
# first builds keep the CPUs busy, so the downloads no longer add to CI's wall time. The
# caller has `set -euo pipefail` and is in the repository root.

# Debian packages, with sudo when not root.
apt_install() {
    local sudo=""
    [ "$(id -u)" = 0 ] || sudo=sudo
    $sudo apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends "$@" >/dev/null
}

# pip and venv for the Python tools below.
install_pip() {
    python3 -m pip --version >/dev/null 2>&1 && python3 -c "import ensurepip" 2>/dev/null && return 0
    apt_install python3-pip python3-venv
}

# Python onnxruntime (the version `vgloc runtime install` fetches) and numpy: $ORT_VENV.
install_ort_python() {
    local version
    version=$(sed -n 's/^pub const DEFAULT_VERSION: &str = "\(.*\)";/\1/p' src/model/runtime/library.rs)
    test -n "$version"
    ORT_VENV=${ORT_PY_VENV:-${TMPDIR:-/tmp}/vgloc-ci-ort-venv}
    if ! "$ORT_VENV/bin/python" -c "import numpy, onnxruntime; assert onnxruntime.__version__ == '$version'" 2>/dev/null; then
        python3 -m venv "$ORT_VENV"
        "$ORT_VENV/bin/pip" install --quiet --disable-pip-version-check --only-binary :all: \
            "onnxruntime==$version" numpy
    fi
}

# Milvus Standalone 2.3.5 (PyPI `milvus`): $MILVUS_VENV.
install_milvus() {
    MILVUS_VENV=${MILVUS_VENV:-${TMPDIR:-/tmp}/vgloc-ci-milvus-venv}
    if [ ! -x "$MILVUS_VENV/bin/milvus-server" ]; then
        python3 -m venv "$MILVUS_VENV"
        "$MILVUS_VENV/bin/pip" install --quiet --disable-pip-version-check milvus==2.3.5
    fi
}

SCHEMATHESIS_VERSION=4.32.5
PILLOW_VERSION=12.0.0
# schemathesis and Pillow (pinned): $SCHEMATHESIS_VENV; promtool from Debian's
# `prometheus` package (unpacked, not installed): $PROMTOOL.
install_contract_tools() {
    SCHEMATHESIS_VENV=${SCHEMATHESIS_VENV:-${TMPDIR:-/tmp}/vgloc-ci-schemathesis-venv}
    local venv=$SCHEMATHESIS_VENV
    if ! "$venv/bin/schemathesis" --version 2>/dev/null | grep -qF "$SCHEMATHESIS_VERSION" ||
        ! "$venv/bin/python" -c "import PIL; assert PIL.__version__ == '$PILLOW_VERSION'" 2>/dev/null; then
        python3 -m venv "$venv"
        "$venv/bin/pip" install --quiet --disable-pip-version-check --only-binary :all: \
            "schemathesis==$SCHEMATHESIS_VERSION" "pillow==$PILLOW_VERSION"
    fi
    PROMTOOL=$(command -v promtool || true)
    if [ -z "$PROMTOOL" ]; then
        local dir=${TMPDIR:-/tmp}/vgloc-ci-promtool
        if [ ! -x "$dir/usr/bin/promtool" ]; then
            mkdir -p "$dir"
            local sudo=""
            [ "$(id -u)" = 0 ] || sudo=sudo
            (cd "$dir" && { apt-get download prometheus >/dev/null 2>&1 ||
                { $sudo apt-get update -qq && apt-get download prometheus >/dev/null; }; } &&
                dpkg-deb -x prometheus_*.deb . && rm -f prometheus_*.deb)
        fi
        PROMTOOL=$dir/usr/bin/promtool
    fi
}

# Debian's chromium, node and npm, curl, and the page test's npm packages.
install_browser() {
    local need=()
    command -v chromium >/dev/null || need+=(chromium)
    command -v node >/dev/null || need+=(nodejs)
    command -v npm >/dev/null || need+=(npm)
    command -v curl >/dev/null || need+=(curl)
    [ ${#need[@]} -eq 0 ] || apt_install "${need[@]}"
    local want have
    want=$(sed -n 's/.*"playwright-core": "\(.*\)".*/\1/p' tests/browser/package.json)
    have=$(sed -n 's/^  "version": "\(.*\)".*/\1/p' tests/browser/node_modules/playwright-core/package.json 2>/dev/null || true)
    [ -n "$want" ] && [ "$want" = "$have" ] ||
        (cd tests/browser && npm ci --no-audit --no-fund --loglevel=error)
}

# Everything above, one after another (apt takes one lock at a time).
install_all() {
    install_pip
    install_ort_python
    install_milvus
    install_contract_tools
    install_browser
}
