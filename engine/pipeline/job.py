"""One texture job assembled and run from its parameters, for the CLI and the worker alike: the backend
from its name (the oracle's scheduler rule), each job's own scheduler on a resident model, the memory
budget, the pipeline and the outputs."""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping
from pathlib import Path

from engine.backends.base import DiffusionBackend
from engine.chunks import MemoryBudget, resident_bytes
from engine.costs import check_memory_fits
from engine.errors import ParamError
from engine.geometry.raster import GLContext
from engine.meshdata import Mesh
from engine.params import MODELS, TextureParams
from engine.pipeline.diffusion import CancelCheck, Progress, check_cancel
from engine.pipeline.outputs import write_outputs
from engine.pipeline.prepare import Prepared
from engine.pipeline.references import ReferenceMisaligned, read_references
from engine.pipeline.result import TextureResult
from engine.pipeline.texture import texture_mesh

MAX_REFERENCE_PIXELS = 4096 * 4096  # a reference image's pixels, unless the caller's caps say less
log = logging.getLogger("meshtex.engine")
ORACLE_SCHEDULER = "ddim"  # the oracle's answer is DDIM's deterministic trajectory to its reference


def check_scheduler(model: str, scheduler: str) -> None:
    """Refuse a scheduler the model cannot run (:class:`ParamError`, ``invalid_params``)."""
    if model.partition(":")[0] == "oracle" and scheduler != ORACLE_SCHEDULER:
        raise ParamError(f"the oracle runs with the {ORACLE_SCHEDULER} scheduler, got {scheduler!r}")


def with_scheduler(backend: DiffusionBackend, scheduler: str) -> DiffusionBackend:
    """A resident backend given a fresh scheduler of the kind a job asked for (the model stays loaded)."""
    from engine.backends.sd2 import make_scheduler

    backend.scheduler = make_scheduler(scheduler, backend.scheduler.config)
    return backend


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
        from engine.backends.tiny import load_tiny

        return load_tiny(seed=seed, device=device, scheduler=scheduler)
    if name == "oracle":
        if not arg:
            raise ValueError("model 'oracle' needs a reference mesh: oracle:PATH")
        check_scheduler(name, scheduler)
        from engine.backends.oracle import OracleBackend
        from engine.io.mesh import load_mesh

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


def load_images_backend(
    spec: str,
    *,
    device: str = "cpu",
    model_path: str | os.PathLike[str] | None = None,
    t2i_model_path: str | os.PathLike[str] | None = None,
    scheduler: str = "ddim",
    seed: int = 0,
) -> tuple[DiffusionBackend, list[str]]:
    """The backend for Alg. 1 (consistent 2D diffusion) and its warnings. Alg. 1 has no geometry, so it
    runs on a text-to-image SD 2.x model (SD 2.1 base, looked for in ``t2i_model_path``, then
    MESHTEX_T2I_MODEL_PATH, then the Hugging Face cache); without one, ``sd2-depth`` with a flat depth map
    (outside what it was trained on), and a warning saying so. ``tiny`` is the tiny text-to-image model."""
    name = spec.partition(":")[0]
    if name == "tiny":
        from engine.backends.tiny import load_tiny

        return load_tiny(seed=seed, device=device, scheduler=scheduler, depth=False), []
    if name != "sd2-depth":
        raise ValueError(f"model must be sd2-depth or tiny for images (the oracle needs a mesh): {spec!r}")
    from engine.backends.sd2 import ModelNotFoundError, load_sd2_depth, load_sd2_t2i

    try:
        return load_sd2_t2i(t2i_model_path, device=device, scheduler=scheduler), []
    except ModelNotFoundError as exc:
        backend = load_sd2_depth(model_path, device=device, scheduler=scheduler)
        return backend, [
            "no text-to-image SD 2.x model was found, so Alg. 1 ran on sd2-depth with a flat depth map, "
            f"which it was not trained on: {exc.message}"
        ]


def run_texture_job(
    mesh: Mesh,
    params: TextureParams,
    *,
    backend: DiffusionBackend,
    glctx: GLContext,
    out_dir: str | os.PathLike[str],
    mesh_name: str,
    memory_budget: str | None = None,
    progress: Progress | None = None,
    should_cancel: CancelCheck | None = None,
    prepared: Prepared | None = None,
    references: Mapping[str, bytes] | None = None,
    max_image_pixels: int = MAX_REFERENCE_PIXELS,
) -> tuple[TextureResult, dict]:
    """Texture ``mesh`` and write the outputs ``params`` asks for into ``out_dir``, under a fresh
    memory budget on the backend's device (``memory_budget``: "auto", a size such as "6GiB", or None
    for auto). ``references``: the images ``params.references`` names, by name (read under
    ``max_image_pixels``); a reference that does not fit the mesh leaves ``reference_overlap.png`` in
    ``out_dir``. Returns the result and the manifest (its ``artifacts``: what was written)."""
    report = progress or (lambda stage, step, total: None)
    memory = MemoryBudget.for_device(backend.device, memory_budget)
    # what no chunking can shrink must fit what the budget leaves (the API checks it at submit too)
    check_memory_fits(params, len(mesh.materials), memory.limit - resident_bytes(memory))
    refs = read_references(params.references, references or {}, max_image_pixels) if params.references else []
    try:
        result = texture_mesh(
            mesh,
            params,
            backend=backend,
            glctx=glctx,
            progress=report,
            should_cancel=should_cancel,
            memory=memory,
            prepared=prepared,
            references=refs,
        )
    except ReferenceMisaligned as exc:  # the overlap, drawn, for whoever sent the art
        from engine.io.export import atomic_write, png_bytes

        Path(out_dir).mkdir(parents=True, exist_ok=True)
        atomic_write(Path(out_dir) / "reference_overlap.png", png_bytes(exc.overlap))
        raise
    check_cancel(should_cancel)  # nothing is written for a job canceled (or past its deadline) by now
    report("export", 0, 1)
    manifest = write_outputs(glctx, result, Path(out_dir), mesh_name=mesh_name)
    report("export", 1, 1)
    peak = result.metrics["memory"]
    if not peak["within_budget"]:
        log.warning(
            "%s peaked at %.2f GiB on %s, over its memory budget of %.2f GiB (MESHTEX_MEMORY_BUDGET): "
            "one view's work, or what is resident, takes more than the budget leaves",
            mesh_name,
            peak["peak_gib"],
            peak["device"],
            peak["budget_gib"],
        )
    return result, manifest
