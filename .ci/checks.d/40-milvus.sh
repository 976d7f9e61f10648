#!/usr/bin/env bash
# The Milvus backend against a real Milvus Standalone 2.3.5 (PyPI `milvus`), started in a
# private network namespace (it listens on every interface) with the tests beside it.
# About 1 minute for the venv and pip install, 5-50 s for Milvus to start, the tests, and
# up to 15 s for a clean stop.
set -euo pipefail
cd "$(dirname "$0")/../.."
. .ci/install.sh
install_milvus
MILVUS_VENV=$MILVUS_VENV nice -n 5 deploy/milvus-netns.sh \
    cargo test --release --offline --test milvus -- --test-threads 2
