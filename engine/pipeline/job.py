"""One texture job assembled and run in its :class:`JobContext`, for the CLI and the worker alike: the
memory check, the references, the pipeline and the outputs (the backend comes loaded:
:mod:`engine.backends.loading`; the reference mesh an ``oracle:PATH`` spec names is read here)."""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping
from dataclasses import replace
from pathlib import Path

from engine.chunks import MemoryBudget, resident_bytes
from engine.costs import check_memory_fits
from engine.io.result import TextureResult
from engine.meshdata import Mesh
from engine.pipeline.context import JobContext
from engine.pipeline.outputs import write_outputs
from engine.pipeline.prepare import Prepared
from engine.pipeline.references import ReferenceMisaligned, read_references
from engine.pipeline.texture import texture_mesh

MAX_REFERENCE_PIXELS = 4096 * 4096  # a reference image's pixels, unless the caller's caps say less
log = logging.getLogger("meshtex.engine")


def read_reference(model: str, texture: str | os.PathLike[str] | None = None) -> Mesh | None:
    """The reference mesh a model spec ``NAME:PATH`` names (the oracle's: ``oracle:PATH``), read, with
    ``texture`` (an image file) in place of its own; None for a spec without a path. The caller hands it
    to :func:`engine.backends.loading.load_backend` as ``reference``."""
    path = model.partition(":")[2]
    if not path:
        return None
    from engine.io.mesh import load_mesh

    reference = load_mesh(path)
    if texture:
        import numpy as np
        from PIL import Image

        reference = reference.with_texture(np.asarray(Image.open(texture).convert("RGBA")))
    return reference


def run_texture_job(
    mesh: Mesh,
    ctx: JobContext,
    *,
    out_dir: str | os.PathLike[str],
    mesh_name: str,
    prepared: Prepared | None = None,
    references: Mapping[str, bytes] | None = None,
    max_image_pixels: int = MAX_REFERENCE_PIXELS,
) -> tuple[TextureResult, dict]:
    """Texture ``mesh`` in the job ``ctx`` and write the outputs its parameters ask for into
    ``out_dir``, under the context's memory budget (None: a fresh "auto" one on the backend's device:
    :meth:`JobContext.create` makes one from a setting). ``references``: the images
    ``params.references`` names, by name (read under ``max_image_pixels``); a reference that does not
    fit the mesh leaves ``reference_overlap.png`` in ``out_dir``. Returns the result and the manifest
    (its ``artifacts``: what was written)."""
    if ctx.memory is None:
        ctx = replace(ctx, memory=MemoryBudget.for_device(ctx.device))
    params, memory = ctx.params, ctx.memory
    # what no chunking can shrink must fit what the budget leaves (the API checks it at submit too)
    check_memory_fits(params, len(mesh.materials), memory.limit - resident_bytes(memory))
    refs = read_references(params.references, references or {}, max_image_pixels) if params.references else []
    try:
        result = texture_mesh(mesh, ctx, prepared=prepared, references=refs)
    except ReferenceMisaligned as exc:  # the overlap, drawn, for whoever sent the art
        from engine.io.png import atomic_write, png_bytes

        Path(out_dir).mkdir(parents=True, exist_ok=True)
        atomic_write(Path(out_dir) / "reference_overlap.png", png_bytes(exc.overlap))
        raise
    ctx.check_cancel()  # nothing is written for a job canceled (or past its deadline) by now
    ctx.progress("export", 0, 1)
    manifest = write_outputs(ctx.glctx, result, Path(out_dir), mesh_name=mesh_name)
    ctx.progress("export", 1, 1)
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
