#!/usr/bin/env bash
# Creates (once) a separate virtualenv holding PyPI's `openpi-client`, the client robot-learning
# users run against openpi-style policy servers. It pins numpy < 2, which clashes with .venv, so it
# lives apart; tests/test_serve_openpi.py drives `robot-dift serve` with it in a subprocess.
#   usage: bash scripts/setup_openpi_client_venv.sh [VENV_DIR]   (default .venv-openpi)
# Prints the venv's python path on success. Idempotent: a ready venv is left untouched.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${1:-${OPENPI_CLIENT_VENV:-.venv-openpi}}
PY=${PYTHON:-python3}
if [ -x "$VENV/bin/python" ] && "$VENV/bin/python" -c "import openpi_client.websocket_client_policy, openpi_client.action_chunk_broker" 2>/dev/null; then
  echo "$VENV/bin/python"
  exit 0
fi
"$PY" -m venv "$VENV"
"$VENV/bin/python" -m pip install -q --disable-pip-version-check "openpi-client>=0.1" typing_extensions >&2  # 0.1.2 imports typing_extensions without declaring it
"$VENV/bin/python" -c "import openpi_client.websocket_client_policy, openpi_client.action_chunk_broker"
echo "$VENV/bin/python"
