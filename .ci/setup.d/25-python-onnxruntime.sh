#!/usr/bin/env bash
# Python onnxruntime (the version `vgloc runtime install` fetches) and numpy in a venv of
# their own, for the test that compares vgloc's timings and outputs with Python's
# (tests/models/bench_extract.rs, python_comparison_reports_both_ratios_per_row), so that it runs
# here instead of skipping. About 30 s with pip's cache of the step before.
set -euo pipefail
cd "$(dirname "$0")/../.."
. .ci/install.sh
install_ort_python
venv=$ORT_VENV
"$venv/bin/python" -c "import onnxruntime; print('Python onnxruntime', onnxruntime.__version__)"
echo "export VGLOC_TEST_PYTHON=$venv/bin/python" >> .ci/env
