#!/usr/bin/env bash
# The Milvus backend against a real Milvus Standalone 2.3.5 (PyPI `milvus`), started in a
# private network namespace (it listens on every interface) with the tests beside it.
# About 1 minute for the venv and pip install, 5-50 s for Milvus to start, the tests, and
# up to 15 s for a clean stop.
set -euo pipefail
cd "$(dirname "$0")/../.."
venv=${MILVUS_VENV:-${TMPDIR:-/tmp}/vgloc-ci-milvus-venv}
if [ ! -x "$venv/bin/milvus-server" ]; then
    python3 -m venv "$venv"
    "$venv/bin/pip" install --quiet --disable-pip-version-check milvus==2.3.5
fi
MILVUS_VENV=$venv nice -n 5 deploy/milvus-netns.sh \
    cargo test --release --offline --test milvus -- --test-threads 2
