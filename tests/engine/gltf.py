"""Run the Khronos glTF-Validator (from the npm registry, installed by scripts/bootstrap.sh --dev)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
NODE_MODULES = ROOT / "tools" / "node" / "node_modules"
SCRIPT = Path(__file__).resolve().parents[1] / "tools" / "validate_gltf.js"


def validate_glb(path: Path) -> dict:
    """The validator's issues object; fails the test when the GLB has errors."""
    node = shutil.which("node")
    if node is None or not (NODE_MODULES / "gltf-validator").is_dir():
        if os.environ.get("CI"):
            pytest.fail("the glTF validator is missing: scripts/bootstrap.sh --dev installs it")
        pytest.skip("node or gltf-validator not installed (scripts/bootstrap.sh --dev installs them)")
    env = {**os.environ, "NODE_PATH": str(NODE_MODULES)}
    proc = subprocess.run(
        [node, str(SCRIPT), str(path)], capture_output=True, text=True, env=env, timeout=120
    )
    assert proc.returncode in (0, 1), proc.stderr
    issues = json.loads(proc.stdout)
    assert issues["numErrors"] == 0, issues["messages"]
    return issues
