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


def pytest_collection_modifyitems(config, items):
    """``gpu`` tests need a CUDA device (``bench/gpu_first_run.sh`` runs them); elsewhere they skip."""
    gpu = [item for item in items if item.get_closest_marker("gpu")]
    if not gpu:
        return
    import torch

    if not torch.cuda.is_available():
        skip = pytest.mark.skip(reason="needs a CUDA device (bench/gpu_first_run.sh runs the gpu tests)")
        for item in gpu:
            item.add_marker(skip)
