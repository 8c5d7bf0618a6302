#!/usr/bin/env bash
# Set up (with the test tools), lint, and run the whole test suite, slow tier included, over
# pytest-xdist workers (MESHTEX_TEST_WORKERS, default 4: most tests wait on servers, browsers and
# worker processes more than they compute). Arguments go to pytest: `-m "not slow"` is the quick
# tier, `-n 0` runs in one process. docs/testing.md has the tiers and their budgets.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/bootstrap.sh --dev
.venv/bin/ruff check .
.venv/bin/ruff format --check .
.venv/bin/lint-imports
exec .venv/bin/python -m pytest -n "${MESHTEX_TEST_WORKERS:-4}" --dist loadgroup "$@"
