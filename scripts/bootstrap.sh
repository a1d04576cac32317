#!/usr/bin/env bash
# Creates .venv (once) and installs robot-dift with its test tools. torch==2.13.0 goes in first,
# on its own, so that no other dependency can make pip pick a different torch build.
# A later call with the same pyproject.toml (and this script) returns at once: pip's no-op check
# costs 15 s of CPU here. ROBOT_DIFT_BOOTSTRAP=force reinstalls.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
stamp=.venv/.robot-dift-bootstrap
want=$(cat pyproject.toml scripts/bootstrap.sh | sha256sum | cut -d' ' -f1)
if [ "${ROBOT_DIFT_BOOTSTRAP:-}" != force ] && [ -x .venv/bin/python ] && [ "$(cat "$stamp" 2>/dev/null)" = "$want" ]; then
  exit 0
fi
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -c "import torch, sys; sys.exit(0 if torch.__version__.startswith('2.13.0') else 1)" 2>/dev/null \
  || .venv/bin/python -m pip install -q "torch==2.13.0"
.venv/bin/python -m pip install -q -e ".[dev]"
echo "$want" > "$stamp"
