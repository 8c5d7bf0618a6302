"""Shared fixtures: one GL context per test session, generated meshes, the optional shared meshes."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SHARED_MESHES = Path(os.environ.get("MESHTEX_SHARED_MESHES", ROOT.parent / "shared" / "meshes"))
ARTIFACTS = ROOT / "test-artifacts"


@pytest.fixture(scope="session")
def glctx():
    from engine.raster import GLContext

    ctx = GLContext.create()
    yield ctx
    ctx.release()


@pytest.fixture(scope="session")
def shared_meshes() -> Path:
    if not SHARED_MESHES.is_dir():
        pytest.skip(f"real test meshes not present at {SHARED_MESHES}")
    return SHARED_MESHES


@pytest.fixture
def artifacts() -> Path:
    ARTIFACTS.mkdir(exist_ok=True)
    return ARTIFACTS
