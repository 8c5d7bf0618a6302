"""Run the Khronos glTF-Validator (from the npm registry, installed by scripts/bootstrap.sh --dev)."""

from __future__ import annotations

import functools
import json
import os
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
NODE_MODULES = ROOT / "tools" / "node" / "node_modules"
SCRIPT = Path(__file__).resolve().parents[1] / "tools" / "validate_gltf.js"


def validate_glb(path: Path, *, input: Path | None = None) -> dict:
    """The validator's issues object; fails the test when the GLB has an error, a warning or an
    object nothing uses (``UNUSED_OBJECT``): of those, only the warnings the ``input`` it was made
    from has itself (e.g. a normal map without tangents) are let through."""
    node = shutil.which("node")
    if node is None or not (NODE_MODULES / "gltf-validator").is_dir():
        if os.environ.get("CI"):
            pytest.fail("the glTF validator is missing: scripts/bootstrap.sh --dev installs it")
        pytest.skip("node or gltf-validator not installed (scripts/bootstrap.sh --dev installs them)")
    env = {**os.environ, "NODE_PATH": str(NODE_MODULES)}
    issues = _issues(node, path, env)
    assert issues["numErrors"] == 0, issues["messages"]
    inherited = _codes(node, input, env) if input is not None else set()
    warnings = [m for m in issues["messages"] if m["severity"] == 1 and m["code"] not in inherited]
    assert warnings == [], warnings
    unused = [m for m in issues["messages"] if m["code"] == "UNUSED_OBJECT"]
    assert unused == [], unused
    return issues


@functools.cache
def _input_codes(node: str, path: Path, mtime: float) -> frozenset[str]:
    env = {**os.environ, "NODE_PATH": str(NODE_MODULES)}
    return frozenset(m["code"] for m in _issues(node, path, env)["messages"])


def _codes(node: str, path: Path, env: dict) -> frozenset[str]:
    """The codes of an input's own issues (read once a file: several tests validate against one)."""
    return _input_codes(node, Path(path).resolve(), Path(path).stat().st_mtime)


def _issues(node: str, path: Path, env: dict) -> dict:
    proc = subprocess.run(
        [node, str(SCRIPT), str(path)], capture_output=True, text=True, env=env, timeout=120
    )
    assert proc.returncode in (0, 1), proc.stderr
    return json.loads(proc.stdout)
