#!/usr/bin/env bash
# Sets up .venv (scripts/bootstrap.sh) and runs the quickstart. Extra arguments go to the command.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/bootstrap.sh
exec .venv/bin/robot-dift quickstart "$@"
