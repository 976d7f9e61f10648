#!/usr/bin/env bash
# The onnxruntime library for the runtime tests (tests/models/runtime.rs, tests/models/bench_extract.rs),
# installed the way a user installs it, so that they run here instead of skipping. The
# binary is built with the tests' profile (release), so `cargo test --release` reuses it.
set -euo pipefail
cd "$(dirname "$0")/../.."
. .ci/install.sh
install_pip
cargo build --release --bin vgloc
lib=$(target/release/vgloc runtime install onnxruntime | tail -n 1)
test -f "$lib"
echo "export VGLOC_ORT_LIB=$lib" >> .ci/env
echo "onnxruntime library: $lib"
