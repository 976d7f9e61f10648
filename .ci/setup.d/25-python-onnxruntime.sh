#!/usr/bin/env bash
# Python onnxruntime (the version `vgloc runtime install` fetches) and numpy in a venv of
# their own, for the test that compares vgloc's timings and outputs with Python's
# (tests/models/bench_extract.rs, python_comparison_reports_both_ratios_per_row), so that it runs
# here instead of skipping. About 30 s with pip's cache of the step before.
set -euo pipefail
cd "$(dirname "$0")/../.."
version=$(sed -n 's/^pub const DEFAULT_VERSION: &str = "\(.*\)";/\1/p' src/model/runtime/library.rs)
test -n "$version"
venv=${ORT_PY_VENV:-${TMPDIR:-/tmp}/vgloc-ci-ort-venv}
if ! "$venv/bin/python" -c "import numpy, onnxruntime; assert onnxruntime.__version__ == '$version'" 2>/dev/null; then
    python3 -m venv "$venv"
    "$venv/bin/pip" install --quiet --disable-pip-version-check --only-binary :all: \
        "onnxruntime==$version" numpy
fi
"$venv/bin/python" -c "import onnxruntime; print('Python onnxruntime', onnxruntime.__version__)"
echo "export VGLOC_TEST_PYTHON=$venv/bin/python" >> .ci/env
