"""Stage 6, the fill: extra views, zoomed on what the job's views missed, painted by a MultiDiffusion
with the main pass's texture as known pixels (the known mask here: :func:`known_pixels`). The visibility
and the choice of views are :mod:`engine.pipeline.fill_plan`."""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from engine.backends.base import DiffusionBackend, depth_condition
from engine.chunks import Chunker, MemoryBudget
from engine.geometry.bake import fit_texture
from engine.geometry.cameras import Camera
from engine.geometry.project import gather, sample_texture, splat, taps, view_weights
from engine.geometry.raster import GBuffers, GLContext, rasterize, rasterize_uv
from engine.meshdata import Mesh
from engine.params import (
    TextureParams,
    fill_cap,
)
from engine.pipeline.diffusion import (
    CancelCheck,
    KnownPixels,
    Progress,
    check_cancel,
    decode_views,
    multiview_diffusion,
)
from engine.pipeline.fill_plan import (
    FillPlan,
    candidate_cameras,
    chart_cells,
    grid_size,
    measure_visibility,
    plan_fill,
    seen_by,
    soft_mask,
    texel_weights,
)
from engine.pipeline.result import JobGeometry


@dataclass(frozen=True)
class FillOutcome:
    """What the fill stage did (:func:`fill_unseen`).

    cameras: the F fill views. views: (F, 3, H, W) their decoded images, or None. uv, weights: (F, H, W,
    2) and (F, H, W) their uv buffers and bake weights (0 where the main pass's texture is kept).
    visible, seen_before, seen_after: (G*G,) bool cells of the visibility grid (None when the fill is
    off). cell_face: (G*G,) int64 face under each cell, -1 outside the charts. info: the plan's report.
    coverage_before: the chart coverage of the main views' own bake.
    """

    cameras: list[Camera]
    views: torch.Tensor | None
    uv: torch.Tensor | None
    weights: torch.Tensor | None
    visible: torch.Tensor | None
    seen_before: torch.Tensor | None
    seen_after: torch.Tensor | None
    cell_face: torch.Tensor | None
    info: dict
    coverage_before: float | None

    @classmethod
    def none(cls, params: TextureParams) -> FillOutcome:
        return cls([], None, None, None, None, None, None, None, {"mode": params.fill_mode, "cap": 0}, None)

    def metrics(self, face_material: np.ndarray, material_report: list[dict]) -> dict:
        """metrics.json's visibility figures and ``fill`` section; adds each material's own visible
        coverage to its entry of ``material_report``."""
        if self.visible is None:
            return {"visible_coverage": None, "visible_coverage_after_fill": None, **self.info, "views": []}
        total = max(1, int(self.visible.sum()))
        before = int(self.seen_before.sum()) / total
        after = int(self.seen_after.sum()) / total
        cell_mat = torch.full_like(self.cell_face, -1)
        inside = self.cell_face >= 0
        cell_mat[inside] = torch.from_numpy(face_material)[self.cell_face[inside]]
        for entry in material_report:
            cells = self.visible & (cell_mat == int(entry["material"]))
            n = int(cells.sum())
            entry["visible_texels"] = n
            entry["visible_coverage"] = int((self.seen_before & cells).sum()) / n if n else None
            entry["visible_coverage_after_fill"] = int((self.seen_after & cells).sum()) / n if n else None
        return {"visible_coverage": before, "visible_coverage_after_fill": after, **self.info}


def fill_look(
    backend: DiffusionBackend,
    glctx: GLContext,
    params: TextureParams,
    geo: JobGeometry,
    views: torch.Tensor,
    report: Progress,
    should_cancel: CancelCheck | None,
    memory: MemoryBudget,
    fill_cache: dict,
) -> FillOutcome:
    """Stage 6 for one look's decoded views; ``fill_cache`` keeps the visibility and the plan, which
    are geometry, from the first look for the others."""
    if fill_cap(params) == 0:
        return FillOutcome.none(params)
    return fill_unseen(
        backend,
        glctx,
        params,
        geo.target,
        geo.cameras,
        geo.img_buf,
        geo.img_w,
        views,
        geo.charts,
        geo.latent_size,
        report,
        should_cancel,
        memory,
        cache=fill_cache,
        only_faces=geo.selection.faces,
    )


def known_pixels(
    backend: DiffusionBackend,
    gbuf: GBuffers,
    texture: torch.Tensor,
    known: torch.Tensor,
    params: TextureParams,
    memory: MemoryBudget | None,
) -> KnownPixels:
    """The fill views' known pixels: the main pass's texture where the views saw the surface, encoded,
    with a mask softened by a Gaussian of one latent pixel. The known region is ``known``, (G*G,) bool
    cells of the fill plan's gap-free grid, sampled nearest (the texture-resolution map of what the bake
    observed has gaps between a view's pixels, and a fill view would repaint through them). Their noise
    is the views' own (:class:`KnownPixels`)."""
    device = backend.device
    n, h = gbuf.num_views, gbuf.resolution
    scale = backend.vae_scale_factor
    size = math.isqrt(known.numel())
    texture, known = texture.to(device), known.to(device)
    soft = torch.zeros(n, 1, h, h)

    def encode(s: slice) -> torch.Tensor:
        # per chunk of views, so the taps and images stay within the job's memory budget
        uv, on = gbuf.uv[s].to(device), gbuf.mask[s].to(device)
        hard = torch.zeros_like(on)
        hard[on] = known[taps(uv[on], size, "nearest").index[:, 0]]
        part = soft_mask(hard, radius=float(max(1, scale)), within=on)
        soft[s] = part.cpu()  # by slice: a chunk retried after an out-of-memory writes the same rows
        images = torch.where(on[:, None], sample_texture(texture, uv), 0.5)
        return backend.encode(images).float()

    encoder = Chunker(n, params.view_chunk, device, budget=memory, stage="fill_encode")
    with torch.no_grad():
        latents = encoder.map(encode)
    lat_mask = F.avg_pool2d(soft, scale) if scale > 1 else soft
    return KnownPixels(latents, lat_mask.to(device))


def fill_unseen(
    backend: DiffusionBackend,
    glctx: GLContext,
    params: TextureParams,
    target: Mesh,
    cameras: list[Camera],
    img_buf: GBuffers,
    img_w: torch.Tensor,
    views: torch.Tensor,
    charts: torch.Tensor,
    latent_size: int,
    report: Progress,
    should_cancel: CancelCheck | None,
    memory: MemoryBudget | None,
    *,
    cache: dict | None = None,
    only_faces: np.ndarray | None = None,
) -> FillOutcome:
    """Stage 6: the texels some exterior camera sees but no view of the job did, painted by the model.

    a. visibility from ``fill_candidates`` directions over the sphere (and the job's views);
    b. fill views picked greedily until ``fill_target`` or ``fill_views``, each zoomed on its hole;
    c. the main views' own bake (the known texture);
    d. MultiDiffusion over the fill views (``joint``; ``sequential``: one at a time, the texture
       re-baked after each) with the known pixels blended in at every step (:class:`KnownPixels`);
    e. their bake weights: 0 on the known texture, ramping up across its soft edge.

    a and b are geometry: ``cache`` (a dict) keeps them for the next look of a job with variants.
    ``only_faces`` ((F,) bool, a ``materials`` selection): only their texels are painted."""
    device = backend.device
    size = grid_size(params.texture_size, params.resolution)
    report("fill", 0, 1)
    lap = Laps()
    cache = {} if cache is None else cache
    if "plan" not in cache:
        cache.update(plan_views(glctx, params, target, cameras, img_buf, size, only_faces, lap))
    vis, seen, cell_face, plan = cache["vis"], cache["seen"], cache["cell_face"], cache["plan"]
    info = {"mode": params.fill_mode, "cap": fill_cap(params), "target": params.fill_target}
    info.update(candidates=len(vis.candidates), grid=size, visible_texels=vis.count, stopped=plan.reason)
    info["latent_texture_sizes"] = []
    lap("pick")
    # c. the known texture: the main views' own bake (only when there is something to paint)
    charts_d = charts.to(device)
    coverage_before = None
    if plan.cameras:
        baked = fit_texture(
            views, img_buf.uv.to(device), img_w.to(device), params.texture_size, chart_mask=charts_d
        )
        texture, observed = baked.texture, baked.observed
        coverage_before = float((observed.cpu() & charts).sum()) / max(1, int(charts.sum()))
    known = cache["known"].clone()  # what the main views saw, on the plan's gap-free grid
    lap("known_bake")
    # d. paint them
    groups = [plan.cameras] if params.fill_mode == "joint" else [[c] for c in plan.cameras]
    groups = [g for g in groups if g]
    total = max(1, len(groups) * params.steps)
    done_views, done_uv, done_w = [], [], []
    for g, cams in enumerate(groups):
        check_cancel(should_cancel)
        offset = g * params.steps
        views_g, uv_g, w_g, fill_latent = paint_group(
            backend, glctx, params, target, cams, cameras, texture, known, latent_size, g,
            lambda _s, i, _n, offset=offset: report("fill", offset + i, total), should_cancel, memory, lap,
        )  # fmt: skip
        info["latent_texture_sizes"].append(fill_latent)
        done_views.append(views_g)
        done_uv.append(uv_g)
        done_w.append(w_g)
        if params.fill_mode == "sequential" and g < len(groups) - 1:
            baked = fit_texture(
                torch.cat([views, *[v.to(views.device) for v in done_views]]),
                torch.cat([img_buf.uv, *done_uv]).to(device),
                torch.cat([img_w, *done_w]).to(device),
                params.texture_size,
                chart_mask=charts_d,
            )
            texture = baked.texture
            known |= seen_by(grid_weights(uv_g, w_g, size))  # and now what this group painted
            lap("known_bake")
    report("fill", total, total)
    fill_views = torch.cat(done_views) if done_views else None
    fill_uv = torch.cat(done_uv) if done_uv else None
    fill_w = torch.cat(done_w) if done_w else None
    after = seen.clone()
    if fill_w is not None:
        after |= seen_by(grid_weights(fill_uv, fill_w, size)) & vis.visible
    info["views"] = views_report(plan)
    lap("report")
    info["seconds"] = lap.seconds
    info["unet_calls"] = len(plan.cameras) * params.steps  # view-steps, each 2 batch rows with CFG
    return FillOutcome(
        list(plan.cameras), fill_views, fill_uv, fill_w, vis.visible, seen, after, cell_face, info,
        coverage_before,
    )  # fmt: skip


class Laps:
    """Seconds by part of the fill: each call adds the time since the last one to ``seconds[name]``."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self.clock = time.perf_counter()

    def __call__(self, name: str) -> None:
        now = time.perf_counter()
        self.seconds[name] = self.seconds.get(name, 0.0) + now - self.clock
        self.clock = now


def plan_views(
    glctx: GLContext,
    params: TextureParams,
    target: Mesh,
    cameras: list[Camera],
    img_buf: GBuffers,
    size: int,
    only_faces: np.ndarray | None,
    lap: Callable[[str], None],
) -> dict:
    """Stages 6a and 6b, geometry only: the visibility grid (G*G cells) from ``fill_candidates``
    directions and the job's views, what the views saw, each cell's face, and the fill views picked
    (:func:`engine.pipeline.fill_plan.plan_fill`). Returns {"vis", "seen", "known", "cell_face", "plan"}:
    ``seen`` the visible cells the views saw, ``known`` every cell they saw (the known pixels' region)."""
    res, power = params.resolution, params.weight_power
    valid = target.valid_faces()
    # a. visibility
    vis = measure_visibility(
        glctx, target, candidate_cameras(params.fill_candidates, cameras), res, size, power
    )
    known = seen_by(texel_weights(img_buf, size, power))  # the fill's known pixels, over every material
    seen = known & vis.visible
    cell_face = rasterize_uv(glctx, target.uv, target.faces[valid], size).face_id.reshape(-1)
    cell_face = torch.where(
        cell_face >= 0, torch.from_numpy(np.flatnonzero(valid))[cell_face.clamp_min(0)], -1
    )
    if only_faces is not None:  # the kept materials are not written out: no fill view for them
        inside = (cell_face >= 0) & torch.from_numpy(only_faces)[cell_face.clamp_min(0)]
        vis = dataclasses.replace(vis, visible=vis.visible & inside)
        seen = seen & inside
    lap("visibility")
    # b. the fill views
    plan = plan_fill(
        glctx,
        target,
        vis,
        seen,
        cap=fill_cap(params),
        target=params.fill_target,
        resolution=res,
        power=power,
    )
    return {"vis": vis, "seen": seen, "known": known, "cell_face": cell_face, "plan": plan}


def views_report(plan: FillPlan) -> list[dict]:
    """metrics.json's entry for each fill view of ``plan``: its direction, framing and texels added."""
    return [
        {
            "label": c.label,
            "azimuth": c.azimuth,
            "elevation": c.elevation,
            "direction": list(c.direction),
            "framing": c.framing,
            "half_extent": c.half_extent,
            "center": list(c.center),
            "texels_added": added,
        }
        for c, added in zip(plan.cameras, plan.added, strict=True)
    ]


def paint_group(
    backend: DiffusionBackend,
    glctx: GLContext,
    params: TextureParams,
    target: Mesh,
    cams: list[Camera],
    cameras: list[Camera],
    texture: torch.Tensor,
    known: torch.Tensor,
    latent_size: int,
    g: int,
    report: Progress,
    should_cancel: CancelCheck | None,
    memory: MemoryBudget | None,
    lap: Callable[[str], None],
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, int]:
    """Stage 6d and 6e for one group ``g`` of fill views ``cams`` (all of them in ``joint`` mode): the
    known pixels of the main pass's ``texture`` in the ``known`` grid cells, a MultiDiffusion over the
    group with them blended in (on a latent texture finer by the views' zoom over the job's
    ``cameras``), the decode. Returns the views (F, 3, H, W), their uv (F, H, W, 2), their bake weights
    (F, H, W): 0 where the main pass's texture is kept (:func:`surface_keep`), and the latent texture
    size."""
    device, res, power = backend.device, params.resolution, params.weight_power
    latent_res = res // backend.vae_scale_factor
    verts, valid = target.normalized_vertices(), target.valid_faces()
    fb = rasterize(glctx, verts, target.faces, cams, res, uv=target.uv, face_mask=valid)
    known_px = known_pixels(backend, fb, texture, known, params, memory)
    lap("encode")
    lat_buf = rasterize(glctx, verts, target.faces, cams, latent_res, uv=target.uv, face_mask=valid)
    lat_w = view_weights(lat_buf.normal, lat_buf.mask, lat_buf.view_dirs, power=power)
    depth = depth_condition(fb.depth, fb.mask, latent_res).to(device)
    # a zoomed view puts more pixels on each texel: its latent texture is finer by the zoom
    zoom = max(cameras[0].half_extent / c.half_extent for c in cams) if cameras else 1.0
    fill_latent = int(min(2048, max(latent_size, 4 * round(latent_size * zoom / 4))))
    latents = multiview_diffusion(
        backend, glctx, params, cams, lat_buf, lat_w, depth, fill_latent, report, should_cancel, memory,
        known=known_px, seed=params.seed + 2 + g, stage="fill",
    )  # fmt: skip
    lap("diffuse")
    decoder = Chunker(len(cams), params.view_chunk, device, budget=memory, stage="fill_decode")
    views = decode_views(backend, latents, decoder)
    lap("decode")
    # e. the fill view's own weight: none on what the main views saw, ramping up across the known
    #    region's edge on the surface (on the grid: the image's soft band would cross depth edges)
    w = view_weights(fb.normal, fb.mask, fb.view_dirs, power=power)
    keep = surface_keep(known, chart_cells(glctx, target, math.isqrt(known.numel())))
    on = fb.mask
    # sampled bilinearly: a pixel at a hole's edge keeps some weight, and its taps reach the hole cells
    w[on] = w[on] * (1.0 - gather(keep[None], taps(fb.uv[on], math.isqrt(known.numel()), "bilinear"))[0])
    return views, fb.uv, w, fill_latent


def surface_keep(known: torch.Tensor, charts: torch.Tensor, radius: float = 1.0) -> torch.Tensor:
    """(G*G,) float in [0, 1]: how much of each grid cell the main pass keeps: 1 on the ``known`` (G*G,)
    cells, 0 well outside them, a Gaussian ramp of ``radius`` cells into the holes, normalized over the
    ``charts`` cells (so that it does not fade at a UV seam)."""
    size = math.isqrt(known.numel())
    grid = known.reshape(1, size, size)
    soft = soft_mask(grid, radius, within=charts.reshape(1, size, size)).reshape(-1)
    return torch.maximum(soft, known.float())  # all of a known cell: the ramp runs into the holes


def grid_weights(uv: torch.Tensor, weights: torch.Tensor, size: int) -> torch.Tensor:
    """(F, G*G) each view's bake weight splatted onto the visibility grid, from its uv (F, H, W, 2)
    and weights (F, H, W)."""
    out = torch.zeros(len(weights), size * size)
    for i in range(len(weights)):
        sel = weights[i] > 0
        if bool(sel.any()):
            out[i] = splat(weights[i][sel][None], taps(uv[i][sel], size, "bilinear"))[0]
    return out
