#!/usr/bin/env bash
# The test command (README "Run the tests", .ci/run): installs fisjax with its test dependencies,
# then lints, checks the layers and runs the suite. Extra arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
pip install -e ".[test]"
# Installed without their pins: openpi-client (tests/test_serve.py drives the server with it)
# pins numpy<2, which JAX cannot run with; lerobot (tests/test_data_lerobot.py writes datasets
# with it) pins torch<2.11 and would replace the CPU torch. Their code runs on what is here.
pip install --no-deps "openpi-client==0.1.2" "lerobot==0.4.4"
ruff check .
python tools/check_layers.py
# Two workers (FISJAX_TEST_WORKERS to change), whole files each: module fixtures built once.
# Files start in tests/conftest.py's order (the slowest first), not xdist's count of tests.
python -m pytest -q -n "${FISJAX_TEST_WORKERS:-2}" --dist loadfile --no-loadscope-reorder "$@"
