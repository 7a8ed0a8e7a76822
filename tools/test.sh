#!/usr/bin/env bash
# The test command (README "Run the tests", .ci/run): installs fisjax with its test dependencies,
# then lints, checks the layers and runs the suite. Extra arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
pip install -e ".[test]"
# openpi-client (tests/test_serve.py drives the server with it) pins numpy<2, which JAX cannot
# run with; its code runs on numpy 2, so it is installed without its pins.
pip install --no-deps "openpi-client==0.1.2"
ruff check .
python tools/check_layers.py
python -m pytest -q "$@"
