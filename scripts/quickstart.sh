#!/usr/bin/env bash
# Set up (if needed) and run the main job on the tiny preset. Extra arguments go to the command.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
if .venv/bin/python -c "import coworld_rl.quickstart" 2>/dev/null; then
  exec .venv/bin/coworld-rl quickstart --preset tiny "$@"
fi
exec .venv/bin/coworld-rl collect --preset tiny "$@"
