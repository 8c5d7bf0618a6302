#!/usr/bin/env bash
# The main job: set up, then run the service with its embedded defaults (the API and one worker thread
# over an in-process Redis) on http://127.0.0.1:8000. Extra arguments go to `meshtex serve`.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/bootstrap.sh
exec .venv/bin/meshtex serve "$@"
