#!/usr/bin/env bash
# Sets up .venv (scripts/bootstrap.sh) and runs the default test suite on 2 pytest-xdist workers.
#   bash scripts/test.sh                  the default suite (everything not marked slow/gpu/network/slurm/libero)
#   bash scripts/test.sh --fast           the inner-loop tier: the default suite less the tests marked heavy
#   bash scripts/test.sh -m network       a marker's tests on their own (here: needs the package index)
#   bash scripts/test.sh tests/test_x.py  any pytest arguments; `-n 0` runs in one process
# ROBOT_DIFT_TEST_WORKERS sets the worker count (default 2: this project's machines have 2 cores).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/bootstrap.sh
# loadgroup: tests marked xdist_group(name) share one worker (tests/conftest.py)
exec .venv/bin/python -m pytest -n "${ROBOT_DIFT_TEST_WORKERS:-2}" --dist loadgroup "$@"
