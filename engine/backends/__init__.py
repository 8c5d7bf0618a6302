"""Diffusion backends: ``sd2-depth`` (the real model), ``tiny`` (small random components) and
``oracle:REFERENCE`` (a test instrument). Heavy imports happen inside :func:`load_backend`."""

from __future__ import annotations

import os

from engine.backends.base import DiffusionBackend, ViewSet, depth_condition

MODELS = ("sd2-depth", "tiny", "oracle")


def load_backend(
    spec: str,
    *,
    device: str = "cpu",
    model_path: str | os.PathLike[str] | None = None,
    scheduler: str = "ddim",
    seed: int = 0,
    oracle_shift: float = 0.0,
    oracle_offset: int = 0,
    oracle_scale: int = 1,
    oracle_texture: str | None = None,
    oracle_perturb: str = "targets",
) -> DiffusionBackend:
    """A backend from its spec: ``sd2-depth``, ``tiny`` or ``oracle:PATH`` (a textured reference mesh)."""
    name, _, arg = spec.partition(":")
    if name == "sd2-depth":
        from engine.backends.sd2 import load_sd2_depth

        return load_sd2_depth(model_path, device=device, scheduler=scheduler)
    if name == "tiny":
        from engine.backends.sd2 import load_tiny

        return load_tiny(seed=seed, device=device, scheduler=scheduler)
    if name == "oracle":
        if not arg:
            raise ValueError("model 'oracle' needs a reference mesh: oracle:PATH")
        if scheduler != "ddim":
            raise ValueError(f"the oracle runs with the ddim scheduler, got {scheduler!r}")
        from engine.backends.oracle import OracleBackend
        from engine.mesh import load_mesh

        reference = load_mesh(arg)
        if oracle_texture:
            import numpy as np
            from PIL import Image

            reference = reference.with_texture(np.asarray(Image.open(oracle_texture).convert("RGBA")))
        return OracleBackend(
            reference,
            scale_factor=oracle_scale,
            color_shift=oracle_shift,
            offset_px=oracle_offset,
            device=device,
        )
    raise ValueError(f"model must be one of {MODELS} (oracle as oracle:PATH), got {spec!r}")


__all__ = ["MODELS", "DiffusionBackend", "ViewSet", "depth_condition", "load_backend"]
