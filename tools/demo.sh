#!/usr/bin/env bash
# README demo: set up on first use, then run the main job on built-in data.
set -euo pipefail
cd "$(dirname "$0")/.."
bash tools/setup.sh
exec .venv/bin/starfusion demo "$@"
