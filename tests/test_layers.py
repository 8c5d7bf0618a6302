"""The layer contracts (``[tool.importlinter]`` in pyproject.toml, checked by import-linter): the CLI over
the worker and the HTTP face, both over the job domain, over the engine; the job domain loads no web
framework and no torch, the HTTP face no torch and no worker; nothing in production imports the test
harness; no cycles inside a package."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_the_import_contracts_hold():
    lint = shutil.which("lint-imports", path=str(Path(sys.executable).parent))
    assert lint, "import-linter is missing: scripts/bootstrap.sh --dev installs it"
    proc = subprocess.run([lint], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]
    assert "7 kept, 0 broken" in proc.stdout


@pytest.mark.parametrize(
    ("modules", "absent"),
    [
        ("worker.tasks, worker.runner", ("fastapi", "starlette", "uvicorn")),
        ("service.api.app", ("torch", "diffusers", "worker")),
    ],
)
def test_what_a_process_loads(modules: str, absent: tuple[str, ...]):
    code = (
        f"import sys, {modules};"
        f"bad = [m for m in {absent!r} if m in sys.modules];"
        "print(bad); sys.exit(1 if bad else 0)"
    )
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
