#!/usr/bin/env bash
# README test command: set up on first use, then the whole suite (slow tests included; CI runs this).
#   bash tools/test.sh          everything
#   bash tools/test.sh --fast   the fast tier a developer runs on every change (tests not marked slow)
# Other arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
bash tools/setup.sh
if [ "${1:-}" = "--fast" ]; then
    shift
    exec .venv/bin/python -m pytest -q -m "not slow" "$@"
fi
exec .venv/bin/python -m pytest -q "$@"
