#!/usr/bin/env bash
# The main job: set up, then rebake the generated sample mesh onto a fresh xatlas atlas in out/demo.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/bootstrap.sh
exec .venv/bin/meshtex demo --out "${MESHTEX_DEMO_OUT:-out/demo}" "$@"
