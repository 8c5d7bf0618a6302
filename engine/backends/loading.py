"""A backend by name, through the registry (:mod:`engine.registry`): its loader resolved from its
dotted path, the rules of its scheduler, and a resident backend given each job's own scheduler. The CLI,
the worker, the tests and the benchmarks load every backend here."""

from __future__ import annotations

import importlib
import os
from collections.abc import Callable, Mapping
from typing import Any

from engine.backends.base import DiffusionBackend, LoadRequest
from engine.meshdata import Mesh
from engine.registry import IMAGES, TEXTURE, BackendSpec, backend_spec, check_backend


def resolve(path: str) -> Callable[..., Any]:
    """The function a registry path names (``"package.module:function"``), imported now."""
    module, _, name = path.partition(":")
    return getattr(importlib.import_module(module), name)


def load_backend(
    model: str,
    *,
    device: str = "cpu",
    model_path: str | os.PathLike[str] | None = None,
    scheduler: str = "ddim",
    seed: int = 0,
    reference: Mesh | None = None,
    options: Mapping[str, Any] | None = None,
) -> DiffusionBackend:
    """The texturing backend ``model`` names (a registry name; ``oracle:PATH`` names the oracle, whose
    mesh the caller reads and gives as ``reference``). ``options``: the backend's own (only the oracle
    takes any). Raises :class:`engine.errors.ParamError` for an unknown name or a scheduler it does
    not run."""
    spec = backend_spec(model, TEXTURE)
    check_scheduler(model, scheduler)
    request = LoadRequest(
        device=device,
        model_path=model_path,
        scheduler=scheduler,
        seed=seed,
        reference=reference,
        options=dict(options or {}) if spec.reference else {},
    )
    return resolve(spec.loader)(request)


def load_images_backend(
    model: str,
    *,
    device: str = "cpu",
    model_path: str | os.PathLike[str] | None = None,
    t2i_model_path: str | os.PathLike[str] | None = None,
    scheduler: str = "ddim",
    seed: int = 0,
) -> tuple[DiffusionBackend, list[str]]:
    """The backend for Alg. 1 (consistent 2D diffusion, no geometry) and its warnings, from the
    registry's images loader of ``model`` (:class:`engine.errors.ParamError` for a backend without
    the ``images`` capability)."""
    spec = backend_spec(model, IMAGES)
    check_backend(model, scheduler=scheduler, capability=IMAGES)
    request = LoadRequest(
        device=device, model_path=model_path, t2i_model_path=t2i_model_path, scheduler=scheduler, seed=seed
    )
    return resolve(spec.images_loader or spec.loader)(request)


def check_scheduler(model: str, scheduler: str) -> None:
    """Refuse a scheduler the model cannot run (:class:`engine.errors.ParamError`, ``invalid_params``)."""
    check_backend(model, scheduler=scheduler)


def with_scheduler(backend: DiffusionBackend, scheduler: str) -> DiffusionBackend:
    """A resident backend given a fresh scheduler of the kind a job asked for (the model stays loaded)."""
    from engine.backends.schedulers import make_scheduler

    backend.scheduler = make_scheduler(scheduler, backend.scheduler.config)
    return backend


def has_weights(spec: BackendSpec, model_path: str | os.PathLike[str] | None = None) -> bool:
    """Whether the backend can load here: its weights found (``model_path``, else its environment and
    the cache), or it needs none."""
    return spec.weights is None or bool(resolve(spec.weights)(model_path))
