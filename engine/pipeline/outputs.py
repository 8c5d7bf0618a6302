"""The writers of a texture job: the formats asked for (GLB, OBJ zip, PNG, USDZ), the previews,
metrics.json and manifest.json."""

from __future__ import annotations

import time
from dataclasses import asdict

import numpy as np
import torch
import torch.nn.functional as F

from engine.geometry.cameras import preview_cameras
from engine.geometry.raster import GLContext
from engine.io.png import atomic_write, png_bytes, texture_png
from engine.io.result import JOB_UV, TextureResult, texture_files
from engine.params import ALWAYS_WRITTEN, OUTPUT_ARTIFACTS, OUTPUT_FORMATS


def manifest(result: TextureResult, mesh_name: str, glctx: GLContext, peak_memory: dict) -> dict:
    """Everything needed to reproduce and audit a result."""
    import importlib.metadata as md

    versions = {}
    for pkg in ("meshtex", "torch", "diffusers", "transformers", "trimesh", "xatlas", "moderngl", "numpy"):
        try:
            versions[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            versions[pkg] = None
    return {
        "mesh": mesh_name,
        "params": result.params.model_dump(mode="json"),
        "seed": result.params.seed,
        "model": result.backend,
        "latent_texture_size": result.latent_texture_size,
        "uv": asdict(result.uv_report),
        # what the output did per material and (for a glTF scene) per primitive
        "materials": result.metrics.get("materials", []),
        "primitives": result.metrics.get("primitives", []),
        "renderer": glctx.renderer,
        "versions": versions,
        "seconds": result.timings,
        "peak_memory": peak_memory,
        "memory": result.metrics.get("memory"),
        # the fill views: directions, framing, the texels each added (metrics.json has the same)
        "fill": result.metrics.get("fill"),
        "visible_coverage": result.metrics.get("visible_coverage"),
        "visible_coverage_after_fill": result.metrics.get("visible_coverage_after_fill"),
        # each concept-art reference: its view, look, image and fitted scale, offset, rotation, IoU
        "references": result.metrics.get("references", []),
        # what the reader tolerated in the input (e.g. an OBJ's faces naming texture vertices it lacks)
        "input_notes": list(getattr(getattr(result.source, "obj", None), "notes", ())),
    }


def peak_memory(device: torch.device, memory: dict | None = None) -> dict:
    """The job's peaks: the budget's own record of its device (``memory``, from
    :meth:`MemoryBudget.report`), and the process's RSS high-water mark."""
    import resource

    out = {"host_max_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0}
    if memory:
        key = (
            "gpu_max_allocated_mb" if str(memory.get("device", "")).startswith("cuda") else "host_max_rss_mb"
        )
        out[key] = max(out.get(key, 0.0), memory["peak_bytes"] / 2**20)
    elif device.type == "cuda":
        out["gpu_max_allocated_mb"] = torch.cuda.max_memory_allocated(device) / 2**20
    return out


FILL_MARK = (1.0, 0.55, 0.0)  # the orange frame of a fill view in preview.png and views.png


def mark_fill(images: torch.Tensor, width: int | None = None) -> torch.Tensor:
    """(N, 3, H, W) images with an orange frame (``width`` pixels, default 1/32 of the side): the fill
    views as the previews show them."""
    out = images.clone()
    if not len(out):
        return out
    w = width or max(2, out.shape[-1] // 32)
    color = torch.tensor(FILL_MARK, dtype=out.dtype, device=out.device)[:, None, None]
    out[..., :w, :] = color
    out[..., -w:, :] = color
    out[..., :, :w] = color
    out[..., :, -w:] = color
    return out


def format_writers() -> dict:
    """{output format: writer(result) -> bytes} of the model files (the PNGs are the textures' own)."""
    from engine.io.glb import glb_bytes
    from engine.io.obj_zip import obj_zip_bytes
    from engine.io.usdz import usdz_bytes

    return {"glb": glb_bytes, "zip": obj_zip_bytes, "usdz": usdz_bytes}


def texture_artifacts(result: TextureResult) -> dict[str, object]:
    """{file name: texture} of the ``png`` format: every look's channels on the job's UVs, named as
    in every other format (``texture.png``; with variants ``texture_<look>.png``)."""
    files = texture_files(result)
    return {
        files[(j, JOB_UV, ch)]: texture
        for j, look in enumerate(result.looks)
        for ch, texture in look.textures[JOB_UV].items()
    }


def write_outputs(
    glctx: GLContext, result: TextureResult, out_dir, *, mesh_name: str = "mesh", preview_res: int = 384
) -> dict:
    """Write the formats of ``params.outputs`` (model.glb, model.zip, the textures' PNGs, model.usdz),
    then preview.png, views.png, references.png, metrics.json and manifest.json (each written then
    renamed). Returns the manifest, whose ``artifacts`` lists what was written."""
    import json
    from pathlib import Path

    from engine.geometry.render import grid

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    formats = result.params.outputs
    writers = format_writers()
    written = []
    for fmt in (f for f in OUTPUT_FORMATS if f in formats):
        if fmt == "png":
            for name, texture in texture_artifacts(result).items():
                atomic_write(out / name, texture_png(texture))
                written.append(name)
        else:
            atomic_write(out / OUTPUT_ARTIFACTS[fmt], writers[fmt](result))
            written.append(OUTPUT_ARTIFACTS[fmt])
    # the job's views, then its fill views (framed in orange), then four previews
    nv, nf = len(result.cameras), len(result.fill_cameras)
    cams = list(result.cameras) + list(result.fill_cameras) + preview_cameras(4)
    renders = render_result(glctx, result, cams, preview_res)
    renders[nv : nv + nf] = mark_fill(renders[nv : nv + nf])
    atomic_write(out / "preview.png", png_bytes(grid(renders, columns=max(4, nv + nf))))
    shown = result.views
    if result.fill_views is not None and nf:
        shown = torch.cat([result.views, mark_fill(result.fill_views.to(result.views.dtype))])
    atomic_write(out / "views.png", png_bytes(grid(shown, columns=min(8, len(shown)))))
    if result.reference_art is not None:  # each reference beside the result seen from its view
        art = result.reference_art
        seen = render_result(glctx, result, result.cameras[-len(art) :], preview_res)
        art = F.interpolate(art.float(), size=seen.shape[-2:], mode="bilinear", align_corners=False)
        pairs = torch.stack([art, seen.to(art.dtype)], dim=1).reshape(-1, *art.shape[1:])
        atomic_write(out / "references.png", png_bytes(grid(pairs, columns=2)))
        written.append("references.png")
    timings = {**result.timings, "export": time.perf_counter() - t0}
    metrics = {**result.metrics, "seconds": timings}
    atomic_write(out / "metrics.json", (json.dumps(jsonable(metrics), indent=2) + "\n").encode())
    device = torch.device(result.backend.get("device", "cpu"))
    man = manifest(result, mesh_name, glctx, peak_memory(device, result.metrics.get("memory")))
    man["seconds"] = timings
    man["artifacts"] = written + list(ALWAYS_WRITTEN)
    atomic_write(out / "manifest.json", (json.dumps(jsonable(man), indent=2, default=str) + "\n").encode())
    return man


def render_result(glctx: GLContext, result: TextureResult, cameras: list, resolution: int) -> torch.Tensor:
    """(N, 3, H, W) renders of the result as every output shows it: the new texture on the parts the
    job textured and, with a ``materials`` selection, the other parts in their own materials."""
    from engine.geometry.raster import rasterize
    from engine.geometry.render import render_textured

    renders = render_textured(glctx, result.mesh, cameras, resolution, texture=result.texture)
    chosen, source = result.chosen_materials, result.source
    if chosen is None or source is None or len(source.materials) < 2:
        return renders
    own = render_textured(glctx, source, cameras, resolution)  # face i is the result's face i
    mesh = result.mesh
    faces = rasterize(glctx, mesh.normalized_vertices(), mesh.faces, cameras, resolution).face_id
    kept = ~torch.from_numpy(np.isin(mesh.face_material, sorted(chosen)))
    shown = (faces >= 0) & kept[faces.clamp_min(0)]
    return torch.where(shown[:, None], own, renders)


def jsonable(value):
    """``value`` with dicts and lists walked and non-finite floats as None (JSON has no NaN)."""
    if isinstance(value, dict):
        return {k: jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [jsonable(v) for v in value]
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value
