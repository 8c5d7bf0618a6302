"""What the engine's test modules share: ``FAST``, the parameters of a job that runs in seconds on a CPU
(a module that needs others derives them with :func:`fast`), the ``tiny`` backend, loaded once per
session, and the ``donut`` meshes."""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType

import pytest

# a texture job of seconds on a CPU: few steps and views, small images; the fill has its own tests
# (test_fill.py). Read-only: a module's own parameters are a copy, fast(...).
FAST: Mapping[str, object] = MappingProxyType(
    {
        "steps": 3,
        "resolution": 128,
        "texture_size": 512,
        "views": 4,
        "invert_steps": 2,
        "invert_texture_size": 128,
        "fill_views": 0,
    }
)


def fast(*, drop: tuple[str, ...] = (), **changes: object) -> dict[str, object]:
    """A copy of FAST with ``changes``, less the keys in ``drop`` (those keep the engine's defaults)."""
    params = {k: v for k, v in FAST.items() if k not in drop}
    params.update(changes)
    return params


@pytest.fixture(scope="session")
def tiny():
    """The ``tiny`` backend (seed 0), shared by the session: the jobs leave it as they found it. A test
    that changes a backend (wraps its decode, swaps its scheduler) loads its own with ``load_tiny``."""
    from engine.backends.tiny import load_tiny

    return load_tiny(seed=0)


@pytest.fixture(scope="module")
def donut():
    """A torus with periodic UVs and a 128² texture (a module's own: cheap to make)."""
    from engine.io.samples import torus

    return torus(segments=32, rings=16, texture_size=128)


@pytest.fixture(scope="module")
def small_donut():
    """A coarser torus with a 64² texture."""
    from engine.io.samples import torus

    return torus(segments=24, rings=12, texture_size=64)
