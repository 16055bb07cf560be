#!/usr/bin/env bash
# Set up (if needed) and run the main job: the whole pipeline on the tiny preset, ending in a
# PDMS table. Extra arguments go to `coworld-rl quickstart`.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/coworld-rl quickstart --preset tiny "$@"
