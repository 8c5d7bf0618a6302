"""Stage 6, the fill: extra views, zoomed on what the job's views missed, painted by a MultiDiffusion
with the main pass's texture as known pixels (the known mask here: :func:`known_pixels`) and inverted
against the main views. This module plans the fill and keeps its books (the visibility and the choice
of views are :mod:`engine.pipeline.fill_plan`); each group of views is painted by the pipeline's own
diffusion and inversion, which :func:`engine.pipeline.texture.paint_group` composes and hands in."""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from engine.backends.base import depth_condition
from engine.chunks import Chunker
from engine.costs import fill_cap
from engine.geometry.bake import fit_texture
from engine.geometry.cameras import Camera
from engine.geometry.project import gather, sample_texture, taps, view_weights
from engine.geometry.raster import GBuffers, rasterize, rasterize_uv
from engine.params import LookSpec, TextureParams
from engine.pipeline.context import JobContext
from engine.pipeline.fill_plan import (
    FillPlan,
    Visibility,
    candidate_cameras,
    chart_cells,
    fill_invert_steps,
    grid_size,
    grid_weights,
    measure_visibility,
    plan_fill,
    seen_by,
    soft_mask,
    texel_weights,
)
from engine.pipeline.progress import offset
from engine.pipeline.types import FillOutcome, JobGeometry, KnownPixels, LatentViews
from engine.pipeline.views import Anchor, ViewTexels


@dataclass(frozen=True)
class FillGroup:
    """One group ``g`` of fill views ``cams`` to paint (all of them in ``joint`` mode), for L looks:
    each look's main-pass texture (3, T, T) in ``textures`` and the ``known`` (G*G,) bool grid cells it
    keeps; each look's anchor, its main views held fixed in the fill's inversion (None: no
    inversion); the ``looks`` painted together (None: the job's one) and their ``variant_alpha``."""

    g: int
    cams: list[Camera]
    textures: list[torch.Tensor]
    known: torch.Tensor
    anchors: list[Anchor] | None
    looks: list[LookSpec] | None
    variant_alpha: float

    def seed(self, params: TextureParams) -> int:
        """The single look's fill seed."""
        return params.seed + 2 + self.g

    def specs(self) -> list[LookSpec] | None:
        """Each look's own fill seed, as the single-look fill draws it (None: one look)."""
        if not self.looks:
            return None
        return [LookSpec(k.name, k.prompt, k.negative_prompt, k.seed + 2 + self.g) for k in self.looks]


@dataclass(frozen=True)
class Painted:
    """One group of F fill views painted for L looks.

    views: L tensors (F, 3, H, W), each look's decoded fill views. uv, weights: (F, H, W, 2) and (F, H,
    W), their uv buffers and bake weights (geometry: one for every look). latent_size: the side of the
    group's latent texture. inversions: each look's inversion report (None where it did not run)."""

    views: list[torch.Tensor]
    uv: torch.Tensor
    weights: torch.Tensor
    latent_size: int
    inversions: list[dict | None]


Lap = Callable[[str], None]
PaintGroup = Callable[[JobContext, JobGeometry, FillGroup, Lap], Painted]  # stages 6d to 6f of a group


def fill_look(
    ctx: JobContext, geo: JobGeometry, views: torch.Tensor, cache: dict, paint: PaintGroup
) -> FillOutcome:
    """Stage 6 for one look's decoded views; ``cache`` keeps the visibility and the plan, which are
    geometry, from the first look for the others."""
    if fill_cap(ctx.params) == 0:
        return FillOutcome.none(ctx.params)
    return fill_unseen(ctx, geo, [views], paint, cache=cache)[0]


def fill_looks(
    ctx: JobContext, geo: JobGeometry, views: list[torch.Tensor], looks: list[LookSpec], paint: PaintGroup
) -> list[FillOutcome]:
    """Stage 6 for L coupled looks (``variant_alpha`` > 0): one MultiDiffusion over every look's fill
    views with Alg. 1's joint update, as their main pass ran; ``views``: each look's decoded views."""
    if fill_cap(ctx.params) == 0:
        return [FillOutcome.none(ctx.params) for _ in looks]
    return fill_unseen(ctx, geo, views, paint, looks=looks)


def known_pixels(ctx: JobContext, gbuf: GBuffers, texture: torch.Tensor, known: torch.Tensor) -> KnownPixels:
    """The fill views' known pixels: the main pass's texture where the views saw the surface, encoded,
    with a mask softened by a Gaussian of one latent pixel. The known region is ``known``, (G*G,) bool
    cells of the fill plan's gap-free grid, sampled nearest (the texture-resolution map of what the bake
    observed has gaps between a view's pixels, and a fill view would repaint through them). Their noise
    is the views' own (:class:`KnownPixels`)."""
    backend, params, device = ctx.backend, ctx.params, ctx.device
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

    encoder = Chunker(n, params.view_chunk, device, budget=ctx.memory, stage="fill_encode")
    with torch.no_grad():
        latents = encoder.map(encode)
    lat_mask = F.avg_pool2d(soft, scale) if scale > 1 else soft
    return KnownPixels(latents, lat_mask.to(device))


def fill_unseen(
    ctx: JobContext,
    geo: JobGeometry,
    views: list[torch.Tensor],
    paint: PaintGroup,
    *,
    cache: dict | None = None,
    looks: list[LookSpec] | None = None,
) -> list[FillOutcome]:
    """Stage 6: the texels some exterior camera sees but no view of the job did, painted by the model.

    a. visibility from ``fill_candidates`` directions over the sphere (and the job's views);
    b. fill views picked greedily until ``fill_target`` or ``fill_views``, each zoomed on its hole;
    c. the main views' own bake (the known texture);
    d. MultiDiffusion over the fill views (``joint``; ``sequential``: one at a time, the texture
       re-baked after each) with the known pixels blended in at every step (:class:`KnownPixels`);
    e. their bake weights: 0 on the known texture, ramping up across its soft edge;
    f. with ``invert`` and ``fill_invert``, Alg. 2 over the fill views' latents, the main views held
       fixed: the fill fitted through the decoder against every view that painted where it paints.

    d to f are ``paint``'s, a :class:`FillGroup` at a time. ``views``: each look's decoded views (N, 3,
    H, W); one look, or with ``looks`` L looks painted together (coupled by ``variant_alpha``: Alg. 1).
    a and b are geometry: ``cache`` (a dict) keeps them for the next look of a job with variants. Only
    the ``geo.selection``'s faces are painted. Returns each look's :class:`FillOutcome`."""
    params, device = ctx.params, ctx.device
    size = grid_size(params.texture_size, params.resolution)
    ctx.progress("fill", 0, 1)
    lap = Laps()
    cache = {} if cache is None else cache
    if "plan" not in cache:
        cache.update(plan_views(ctx, geo, size, lap))
    vis, seen, cell_face, plan = cache["vis"], cache["seen"], cache["cell_face"], cache["plan"]
    info = {"mode": params.fill_mode, "cap": fill_cap(params), "target": params.fill_target}
    info.update(candidates=len(vis.candidates), grid=size, visible_texels=vis.count, stopped=plan.reason)
    info["latent_texture_sizes"] = []
    lap("pick")
    # c. the known texture: each look's main views' own bake (only when there is something to paint)
    nl = len(views)
    textures, coverage_before, anchors = [None] * nl, [None] * nl, [None] * nl
    inverting = params.invert and params.fill_invert and fill_invert_steps(params) > 0
    if plan.cameras:
        for j in range(nl):
            textures[j], coverage_before[j] = known_texture(params, geo, views[j], device)
        if inverting:  # the main views, fixed in the fill's inversion
            anchors = anchors_of(ctx, views, geo.img_buf.uv, geo.img_w)
    known = cache["known"].clone()  # what the main views saw, on the plan's gap-free grid
    lap("known_bake")
    # d. to f. paint them
    groups = [plan.cameras] if params.fill_mode == "joint" else [[c] for c in plan.cameras]
    groups = [g for g in groups if g]
    per_group = params.steps + (nl * fill_invert_steps(params) if inverting else 0)
    total = max(1, len(groups) * per_group)
    done = Groups([[] for _ in range(nl)], [], [], [[] for _ in range(nl)])
    alpha = params.variant_alpha if looks else 0.0
    for g, cams in enumerate(groups):
        ctx.check_cancel()
        group = FillGroup(g, cams, textures, known, anchors if inverting else None, looks, alpha)
        painted = paint(
            ctx.with_progress(offset(ctx.progress, "fill", g * per_group, total)), geo, group, lap
        )
        info["latent_texture_sizes"].append(painted.latent_size)
        done.add(painted)
        if params.fill_mode == "sequential" and g < len(groups) - 1:
            # the next group sees what this one painted: in the known texture, its grid and the anchor
            textures = done.known_textures(params, geo, views, device)
            if inverting:
                more = anchors_of(ctx, painted.views, painted.uv, painted.weights)
                anchors = [a.plus(b) for a, b in zip(anchors, more, strict=True)]
            known |= seen_by(grid_weights(painted.uv, painted.weights, size))
            lap("known_bake")
    ctx.progress("fill", total, total)
    info["views"] = views_report(plan)
    info["unet_calls"] = len(plan.cameras) * params.steps  # view-steps, each 2 batch rows with CFG
    info["coupled_looks"] = nl if looks else 1
    return done.outcomes(plan, vis, seen, cell_face, {**info, "seconds": lap.seconds}, coverage_before)


def group_views(
    ctx: JobContext, geo: JobGeometry, group: FillGroup, lap: Lap
) -> tuple[GBuffers, KnownPixels, LatentViews]:
    """Stage 6d's inputs for one group: the fill views' G-buffers at image resolution, the known
    pixels of each look's main-pass texture in the group's ``known`` cells (each look's own latents,
    one mask), and the views at latent resolution, on a latent texture finer than the job's by the
    views' zoom over the job's cameras."""
    backend, params, device, glctx = ctx.backend, ctx.params, ctx.device, ctx.glctx
    res, power, target, cams = params.resolution, params.weight_power, geo.target, group.cams
    latent_res = res // backend.vae_scale_factor
    verts, valid = target.normalized_vertices(), target.valid_faces()
    fb = rasterize(glctx, verts, target.faces, cams, res, uv=target.uv, face_mask=valid)
    parts = [known_pixels(ctx, fb, texture, group.known) for texture in group.textures]
    known_px = parts[0]
    if len(parts) > 1:  # each look's own known latents, one mask
        known_px = KnownPixels(torch.cat([k.latents for k in parts]), parts[0].mask)
    del parts
    lap("encode")
    lat_buf = rasterize(glctx, verts, target.faces, cams, latent_res, uv=target.uv, face_mask=valid)
    lat_w = view_weights(lat_buf.normal, lat_buf.mask, lat_buf.view_dirs, power=power)
    depth = depth_condition(fb.depth, fb.mask, latent_res).to(device)
    # a zoomed view puts more pixels on each texel: its latent texture is finer by the zoom
    zoom = max(geo.cameras[0].half_extent / c.half_extent for c in cams) if geo.cameras else 1.0
    latent = geo.latent_size
    fill_latent = int(min(2048, max(latent, 4 * round(latent * zoom / 4))))
    return fb, known_px, LatentViews(cams, lat_buf, lat_w, depth, fill_latent)


def fill_weights(ctx: JobContext, geo: JobGeometry, fb: GBuffers, known: torch.Tensor) -> torch.Tensor:
    """Stage 6e: the fill views' own bake weights (F, H, W): none on what the main views saw, ramping
    up across the ``known`` region's edge on the surface (on the grid: the image's soft band would
    cross depth edges)."""
    w = view_weights(fb.normal, fb.mask, fb.view_dirs, power=ctx.params.weight_power)
    keep = surface_keep(known, chart_cells(ctx.glctx, geo.target, math.isqrt(known.numel())))
    on = fb.mask
    # sampled bilinearly: a pixel at a hole's edge keeps some weight, and its taps reach the hole cells
    w[on] = w[on] * (1.0 - gather(keep[None], taps(fb.uv[on], math.isqrt(known.numel()), "bilinear"))[0])
    return w


@dataclass
class Groups:
    """The fill's painted groups so far: each look's views (L lists), the uv and weights of each group,
    each look's inversion reports."""

    views: list[list[torch.Tensor]]
    uv: list[torch.Tensor]
    weights: list[torch.Tensor]
    inversions: list[list[dict | None]]

    def add(self, painted: Painted) -> None:
        for j, v in enumerate(painted.views):
            self.views[j].append(v)
            self.inversions[j].append(painted.inversions[j])
        self.uv.append(painted.uv)
        self.weights.append(painted.weights)

    def known_textures(
        self, params: TextureParams, geo: JobGeometry, views: list[torch.Tensor], device: torch.device
    ) -> list[torch.Tensor]:
        """Each look's known texture (3, T, T) again: the bake of its main ``views`` and the groups so
        far (a sequential fill's next group sees what these painted)."""
        uv_all, w_all = torch.cat([geo.img_buf.uv, *self.uv]), torch.cat([geo.img_w, *self.weights])
        out = []
        for j, own in enumerate(views):
            all_views = torch.cat([own, *[v.to(own.device) for v in self.views[j]]])
            out.append(
                fit_texture(
                    all_views, uv_all.to(device), w_all.to(device), params.texture_size,
                    chart_mask=geo.charts.to(device),
                ).texture
            )  # fmt: skip
        return out

    def outcomes(
        self,
        plan: FillPlan,
        vis: Visibility,
        seen: torch.Tensor,
        cell_face: torch.Tensor,
        info: dict,
        before: list[float | None],
    ) -> list[FillOutcome]:
        """Each look's :class:`FillOutcome`, with the cells seen after the fill."""
        size = math.isqrt(seen.numel())
        uv = torch.cat(self.uv) if self.uv else None
        weights = torch.cat(self.weights) if self.weights else None
        after = seen.clone()
        if weights is not None:
            after |= seen_by(grid_weights(uv, weights, size)) & vis.visible
        grids = (vis.visible, seen, after, cell_face)
        out = []
        for j, (views, inversions) in enumerate(zip(self.views, self.inversions, strict=True)):
            own = torch.cat(views) if views else None
            look_info = {**info, "inversion": inversion_report(inversions)}
            out.append(FillOutcome(list(plan.cameras), own, uv, weights, *grids, look_info, before[j]))
        return out


def anchors_of(
    ctx: JobContext, views: list[torch.Tensor], uv: torch.Tensor, weights: torch.Tensor
) -> list[Anchor]:
    """Each look's :class:`Anchor` of its ``views`` (N, 3, H, W) with their ``uv`` (N, H, W, 2) and
    bake ``weights`` (N, H, W), on the inversion's texel grid."""
    params, device = ctx.params, ctx.device
    texels = ViewTexels(uv, weights, params.invert_texture_size, device)
    chunker = Chunker(len(weights), params.view_chunk, device, budget=ctx.memory, stage="spread")
    return [Anchor.of(v, texels, chunker) for v in views]


def known_texture(
    params: TextureParams, geo: JobGeometry, views: torch.Tensor, device: torch.device
) -> tuple[torch.Tensor, float]:
    """Stage 6c for one look: the bake of its main ``views`` (3, T, T), the fill's known texture, and
    its chart coverage."""
    charts = geo.charts.to(device)
    uv, weights = geo.img_buf.uv.to(device), geo.img_w.to(device)
    baked = fit_texture(views, uv, weights, params.texture_size, chart_mask=charts)
    coverage = float((baked.observed.cpu() & geo.charts).sum()) / max(1, int(geo.charts.sum()))
    return baked.texture, coverage


def inversion_report(groups: list[dict | None]) -> dict:
    """metrics.json's ``fill.inversion``: the fill's Alg. 2 over its groups (steps, losses, and the
    gap to the main views where both paint, before and after)."""
    ran = [g for g in groups if g]
    if not ran:
        return {"ran": False}
    keys = ("steps_run", "loss_first", "loss_last", "gap_before", "gap_after", "stopped_nonfinite")
    return {"ran": True, "groups": [{k: g.get(k) for k in keys} for g in ran]}


class Laps:
    """Seconds by part of the fill: each call adds the time since the last one to ``seconds[name]``."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self.clock = time.perf_counter()

    def __call__(self, name: str) -> None:
        now = time.perf_counter()
        self.seconds[name] = self.seconds.get(name, 0.0) + now - self.clock
        self.clock = now


def plan_views(ctx: JobContext, geo: JobGeometry, size: int, lap: Lap) -> dict:
    """Stages 6a and 6b, geometry only: the visibility grid (G*G cells) from ``fill_candidates``
    directions and the job's views, what the views saw, each cell's face, and the fill views picked
    (:func:`engine.pipeline.fill_plan.plan_fill`). Returns {"vis", "seen", "known", "cell_face", "plan"}:
    ``seen`` the visible cells the views saw, ``known`` every cell they saw (the known pixels' region)."""
    glctx, params, target, only_faces = ctx.glctx, ctx.params, geo.target, geo.selection.faces
    res, power = params.resolution, params.weight_power
    valid = target.valid_faces()
    # a. visibility
    vis = measure_visibility(
        glctx, target, candidate_cameras(params.fill_candidates, geo.cameras), res, size, power
    )
    known = seen_by(texel_weights(geo.img_buf, size, power))  # the fill's known pixels, over every material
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


def surface_keep(known: torch.Tensor, charts: torch.Tensor, radius: float = 1.0) -> torch.Tensor:
    """(G*G,) float in [0, 1]: how much of each grid cell the main pass keeps: 1 on the ``known`` (G*G,)
    cells, 0 well outside them, a Gaussian ramp of ``radius`` cells into the holes, normalized over the
    ``charts`` cells (so that it does not fade at a UV seam)."""
    size = math.isqrt(known.numel())
    grid = known.reshape(1, size, size)
    soft = soft_mask(grid, radius, within=charts.reshape(1, size, size)).reshape(-1)
    return torch.maximum(soft, known.float())  # all of a known cell: the ramp runs into the holes
