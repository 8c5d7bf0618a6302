"""Shared fixtures: one GL context per test session, generated meshes, the optional shared meshes; the
artifacts a texture job writes."""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SHARED_MESHES = Path(os.environ.get("MESHTEX_SHARED_MESHES", ROOT.parent / "shared" / "meshes"))
ARTIFACTS = ROOT / "test-artifacts"


@pytest.fixture
def stack(tmp_path):
    """The app over fakeredis, no worker (``service/testing/stack.py``): what the service's and the
    CLI's tests post to."""
    from service.testing.stack import make_stack

    s = make_stack(tmp_path)
    yield s
    s.close()


@pytest.fixture(scope="session")
def glctx():
    from engine.geometry.raster import GLContext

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


@pytest.fixture(scope="session")
def glb() -> bytes:
    """A small textured torus as a GLB upload (bytes: nothing a test does changes it)."""
    from engine.io.glb import mesh_glb_bytes
    from engine.io.samples import torus

    mesh = torus(segments=16, rings=8, texture_size=32)
    return mesh_glb_bytes(mesh, mesh.materials[0].image[..., :3])


# the artifacts of engine.params.ARTIFACTS that only some texture jobs write: the references' picture
# (a job with concept art), a reference that did not fit, and an images job's grid
SOME_JOBS_ONLY = frozenset({"references.png", "reference_overlap.png", "grid.png"})


def texture_artifacts(outputs=None) -> set[str]:
    """The artifacts a texture job without references writes for ``outputs`` (its formats; None: the
    default ones), from engine.params: the formats' files and every artifact that comes with each job."""
    from engine.params import ARTIFACTS, DEFAULT_OUTPUTS, OUTPUT_ARTIFACTS

    formats = DEFAULT_OUTPUTS if outputs is None else tuple(outputs)
    unasked = {name for fmt, name in OUTPUT_ARTIFACTS.items() if fmt not in formats}
    return set(ARTIFACTS) - unasked - SOME_JOBS_ONLY


def pytest_configure(config):
    """Under pytest-xdist each worker gets a temporary directory of its own (the scratch sweeps of the
    processes it starts see only theirs) and one thread for torch, so that parallel workers share the
    cores instead of thrashing them; the processes it starts inherit both."""
    worker = os.environ.get("PYTEST_XDIST_WORKER")
    if not worker:
        return
    root = Path(tempfile.gettempdir())
    for old in root.glob("pytest-meshtex-*-gw*"):  # a finished run's (its controller is gone)
        pid = old.name.split("-")[2]
        if pid.isdigit() and not Path(f"/proc/{pid}").exists():
            shutil.rmtree(old, ignore_errors=True)
    tmp = root / f"pytest-meshtex-{os.getppid()}-{worker}"  # the parent: the xdist controller
    tmp.mkdir(parents=True, exist_ok=True)
    os.environ["TMPDIR"] = str(tmp)
    tempfile.tempdir = None  # gettempdir() reads TMPDIR again
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = os.environ.get("MESHTEX_TEST_THREADS", "1")
    import torch

    torch.set_num_threads(int(os.environ["OMP_NUM_THREADS"]))


# module-scoped fixtures that take seconds to start (servers, a browser, worker processes, the full-size
# model): the tests that use one run on one xdist worker, which starts it once
# what the quick tier (-m "not slow") runs without: a redis-server, a browser and its server
QUICK_TIER_LACKS = {"redis_url", "browser", "server"}
SHARED_FIXTURES = {
    "redis_url",
    "api",
    "workers",
    "server",
    "browser",
    "live",
    "full",
    "farm",
    "contract_api",
    "gpu_host",
}


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(config, items):
    """Tests that share a module's fixtures are one xdist group (``--dist loadgroup``); the slowest
    groups are sent first, so that none is the last one left running. ``gpu`` tests need a CUDA device
    (``bench/gpu_first_run.sh`` runs them); elsewhere they skip."""
    for item in items:
        needs = QUICK_TIER_LACKS & set(item.fixturenames)
        if needs and not item.get_closest_marker("slow"):
            raise pytest.UsageError(
                f"{item.nodeid} uses {sorted(needs)}, which the quick tier lacks: mark it slow"
            )
        if SHARED_FIXTURES & set(item.fixturenames) and not item.get_closest_marker("xdist_group"):
            item.add_marker(pytest.mark.xdist_group(item.module.__name__))
    items.sort(key=lambda item: 0 if item.get_closest_marker("slow") else 1)  # stable: the rest keep order
    gpu = [item for item in items if item.get_closest_marker("gpu")]
    if not gpu:
        return
    import torch

    if not torch.cuda.is_available():
        skip = pytest.mark.skip(reason="needs a CUDA device (bench/gpu_first_run.sh runs the gpu tests)")
        for item in gpu:
            item.add_marker(skip)
