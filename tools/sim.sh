#!/usr/bin/env bash
# The main job: set up, then run a full simulated mission (arguments go to `marted sim`).
set -euo pipefail
cd "$(dirname "$0")/.."
bash tools/setup.sh
exec .venv/bin/marted sim --out run/sim "$@"
