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
from engine.costs import fill_cap
from engine.geometry.bake import fit_texture
from engine.geometry.cameras import Camera
from engine.geometry.project import gather, sample_texture, splat, taps, view_weights
from engine.geometry.raster import GBuffers, GLContext, rasterize, rasterize_uv
from engine.meshdata import Mesh
from engine.params import LookSpec, TextureParams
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
    Visibility,
    candidate_cameras,
    chart_cells,
    grid_size,
    measure_visibility,
    plan_fill,
    seen_by,
    soft_mask,
    texel_weights,
)
from engine.pipeline.inversion import Anchor, ViewTexels, anchor_gap, gan_inversion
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
        backend, glctx, params, geo, [views], report, should_cancel, memory, cache=fill_cache
    )[0]  # fmt: skip


def fill_looks(
    backend: DiffusionBackend,
    glctx: GLContext,
    params: TextureParams,
    geo: JobGeometry,
    views: list[torch.Tensor],
    looks: list[LookSpec],
    report: Progress,
    should_cancel: CancelCheck | None,
    memory: MemoryBudget,
) -> list[FillOutcome]:
    """Stage 6 for L coupled looks (``variant_alpha`` > 0): one MultiDiffusion over every look's fill
    views with Alg. 1's joint update, as their main pass ran; ``views``: each look's decoded views."""
    if fill_cap(params) == 0:
        return [FillOutcome.none(params) for _ in looks]
    return fill_unseen(
        backend, glctx, params, geo, views, report, should_cancel, memory, looks=looks,
        variant_alpha=params.variant_alpha,
    )  # fmt: skip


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
    geo: JobGeometry,
    views: list[torch.Tensor],
    report: Progress,
    should_cancel: CancelCheck | None,
    memory: MemoryBudget | None,
    *,
    cache: dict | None = None,
    looks: list[LookSpec] | None = None,
    variant_alpha: float = 0.0,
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

    ``views``: each look's decoded views (N, 3, H, W); one look, or with ``looks`` L looks painted
    together (``variant_alpha``: Alg. 1's coupling). a and b are geometry: ``cache`` (a dict) keeps
    them for the next look of a job with variants. Only the ``geo.selection``'s faces are painted.
    Returns each look's :class:`FillOutcome`."""
    device = backend.device
    size = grid_size(params.texture_size, params.resolution)
    report("fill", 0, 1)
    lap = Laps()
    cache = {} if cache is None else cache
    if "plan" not in cache:
        faces = geo.selection.faces
        cache.update(plan_views(glctx, params, geo.target, geo.cameras, geo.img_buf, size, faces, lap))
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
            anchors = anchors_of(views, geo.img_buf.uv, geo.img_w, params, memory, device)
    known = cache["known"].clone()  # what the main views saw, on the plan's gap-free grid
    lap("known_bake")
    # d. to f. paint them
    groups = [plan.cameras] if params.fill_mode == "joint" else [[c] for c in plan.cameras]
    groups = [g for g in groups if g]
    per_group = params.steps + (nl * fill_invert_steps(params) if inverting else 0)
    total = max(1, len(groups) * per_group)
    done = Groups([[] for _ in range(nl)], [], [], [[] for _ in range(nl)])
    for g, cams in enumerate(groups):
        check_cancel(should_cancel)
        offset = g * per_group
        painted = paint_group(
            backend, glctx, params, geo.target, cams, geo.cameras, textures, known, geo.latent_size, g,
            lambda _s, i, _n, offset=offset: report("fill", offset + i, total), should_cancel, memory, lap,
            looks=looks, variant_alpha=variant_alpha, anchors=anchors if inverting else None,
        )  # fmt: skip
        info["latent_texture_sizes"].append(painted.latent_size)
        done.add(painted)
        if params.fill_mode == "sequential" and g < len(groups) - 1:
            # the next group sees what this one painted: in the known texture, its grid and the anchor
            uv_all, w_all = torch.cat([geo.img_buf.uv, *done.uv]), torch.cat([geo.img_w, *done.weights])
            for j in range(nl):
                all_views = torch.cat([views[j], *[v.to(views[j].device) for v in done.views[j]]])
                textures[j] = fit_texture(
                    all_views, uv_all.to(device), w_all.to(device), params.texture_size,
                    chart_mask=geo.charts.to(device),
                ).texture  # fmt: skip
            if inverting:
                more = anchors_of(painted.views, painted.uv, painted.weights, params, memory, device)
                anchors = [a.plus(b) for a, b in zip(anchors, more, strict=True)]
            known |= seen_by(grid_weights(painted.uv, painted.weights, size))
            lap("known_bake")
    report("fill", total, total)
    info["views"] = views_report(plan)
    info["unet_calls"] = len(plan.cameras) * params.steps  # view-steps, each 2 batch rows with CFG
    info["coupled_looks"] = nl if looks else 1
    return done.outcomes(plan, vis, seen, cell_face, {**info, "seconds": lap.seconds}, coverage_before)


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
    views: list[torch.Tensor],
    uv: torch.Tensor,
    weights: torch.Tensor,
    params: TextureParams,
    memory: MemoryBudget | None,
    device: torch.device,
) -> list[Anchor]:
    """Each look's :class:`Anchor` of its ``views`` (N, 3, H, W) with their ``uv`` (N, H, W, 2) and
    bake ``weights`` (N, H, W), on the inversion's texel grid."""
    texels = ViewTexels(uv, weights, params.invert_texture_size, device)
    chunker = Chunker(len(weights), params.view_chunk, device, budget=memory, stage="spread")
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


@dataclass(frozen=True)
class Painted:
    """One group of F fill views painted (:func:`paint_group`) for L looks.

    views: L tensors (F, 3, H, W), each look's decoded fill views. uv, weights: (F, H, W, 2) and (F, H,
    W), their uv buffers and bake weights (geometry: one for every look). latent_size: the side of the
    group's latent texture. inversions: each look's inversion report (None where it did not run)."""

    views: list[torch.Tensor]
    uv: torch.Tensor
    weights: torch.Tensor
    latent_size: int
    inversions: list[dict | None]


def paint_group(
    backend: DiffusionBackend,
    glctx: GLContext,
    params: TextureParams,
    target: Mesh,
    cams: list[Camera],
    cameras: list[Camera],
    textures: list[torch.Tensor],
    known: torch.Tensor,
    latent_size: int,
    g: int,
    report: Progress,
    should_cancel: CancelCheck | None,
    memory: MemoryBudget | None,
    lap: Callable[[str], None],
    *,
    looks: list[LookSpec] | None = None,
    variant_alpha: float = 0.0,
    anchors: list[Anchor] | None = None,
) -> Painted:
    """Stage 6d to 6f for one group ``g`` of fill views ``cams`` (all of them in ``joint`` mode): the
    known pixels of each look's main-pass texture (``textures``) in the ``known`` grid cells, a
    MultiDiffusion over the group with them blended in (on a latent texture finer by the views' zoom
    over the job's ``cameras``; with ``looks``, every look's views together, coupled by
    ``variant_alpha``), the bake weights: 0 where the main pass's texture is kept
    (:func:`surface_keep`), and with ``anchors`` (each look's main views, held fixed) Alg. 2 over each
    look's fill latents before the decode."""
    device, res, power = backend.device, params.resolution, params.weight_power
    latent_res = res // backend.vae_scale_factor
    verts, valid = target.normalized_vertices(), target.valid_faces()
    fb = rasterize(glctx, verts, target.faces, cams, res, uv=target.uv, face_mask=valid)
    parts = [known_pixels(backend, fb, texture, known, params, memory) for texture in textures]
    known_px = parts[0]
    if len(parts) > 1:  # each look's own known latents, one mask
        known_px = KnownPixels(torch.cat([k.latents for k in parts]), parts[0].mask)
    del parts
    lap("encode")
    lat_buf = rasterize(glctx, verts, target.faces, cams, latent_res, uv=target.uv, face_mask=valid)
    lat_w = view_weights(lat_buf.normal, lat_buf.mask, lat_buf.view_dirs, power=power)
    depth = depth_condition(fb.depth, fb.mask, latent_res).to(device)
    # a zoomed view puts more pixels on each texel: its latent texture is finer by the zoom
    zoom = max(cameras[0].half_extent / c.half_extent for c in cams) if cameras else 1.0
    fill_latent = int(min(2048, max(latent_size, 4 * round(latent_size * zoom / 4))))
    fill_specs = None
    if looks:  # each look's own fill seed, as the single-look fill draws it
        fill_specs = [LookSpec(k.name, k.prompt, k.negative_prompt, k.seed + 2 + g) for k in looks]
    latents = multiview_diffusion(
        backend, glctx, params, cams, lat_buf, lat_w, depth, fill_latent, report, should_cancel, memory,
        known=known_px, seed=params.seed + 2 + g, stage="fill", looks=fill_specs, variant_alpha=variant_alpha,
    )  # fmt: skip
    del known_px, lat_buf, lat_w, depth
    lap("diffuse")
    # e. the fill view's own weight: none on what the main views saw, ramping up across the known
    #    region's edge on the surface (on the grid: the image's soft band would cross depth edges)
    w = view_weights(fb.normal, fb.mask, fb.view_dirs, power=power)
    keep = surface_keep(known, chart_cells(glctx, target, math.isqrt(known.numel())))
    on = fb.mask
    # sampled bilinearly: a pixel at a hole's edge keeps some weight, and its taps reach the hole cells
    w[on] = w[on] * (1.0 - gather(keep[None], taps(fb.uv[on], math.isqrt(known.numel()), "bilinear"))[0])
    # f. Alg. 2 over each look's fill latents, the main views fixed; then the decode
    f = len(cams)
    decoder = Chunker(f, params.view_chunk, device, budget=memory, stage="fill_decode")
    texels = ViewTexels(fb.uv, w, params.invert_texture_size, device) if anchors else None
    views, inversions = [], []
    for j, block in enumerate(latents.split(f)):
        info = None
        if texels is not None and texels.weight_sum > 0:
            at = params.steps + j * fill_invert_steps(params)  # the progress after the diffusion
            look_report = lambda _s, i, n, at=at: report("fill", at + i, n)  # noqa: E731
            block, info = invert_fill(
                backend, params, block, texels, anchors[j], look_report, should_cancel, memory, decoder
            )
        views.append(decode_views(backend, block, decoder))
        if info is not None:
            info["gap_after"] = anchor_gap(views[-1], texels, anchors[j], decoder)
        inversions.append(info)
    lap("invert" if texels is not None else "decode")
    return Painted(views, fb.uv, w, fill_latent, inversions)


FILL_INVERT_SHARE = 0.5


def fill_invert_steps(params: TextureParams) -> int:
    """The fill inversion's steps: ``FILL_INVERT_SHARE`` of the main one's. Its views start close to
    the main views (they were painted around their texture) and only their edges have to meet; each
    step is a decode and its backward per fill view, which would otherwise make the fill at its cap
    cost as much again as the main pass (docs/benchmarks.md, section 18.5)."""
    steps = int(params.invert_steps or 0)
    return max(1, round(steps * FILL_INVERT_SHARE)) if steps > 0 else 0


def invert_fill(
    backend: DiffusionBackend,
    params: TextureParams,
    latents: torch.Tensor,
    texels: ViewTexels,
    anchor: Anchor,
    report: Progress,
    should_cancel: CancelCheck | None,
    memory: MemoryBudget | None,
    decoder: Chunker,
) -> tuple[torch.Tensor, dict]:
    """Stage 6f for one look: the fill views' latents (F, C, h, w) after :func:`fill_invert_steps` of
    Alg. 2 with the main views as the fixed ``anchor``, and the report (with the gap before it)."""
    before = decode_views(backend, latents, decoder)
    gap_before = anchor_gap(before, texels, anchor, decoder)
    own = params.model_copy(update={"invert_steps": fill_invert_steps(params)})
    inverted, info = gan_inversion(
        backend, latents, texels, own, report, should_cancel, initial=before, memory=memory,
        anchor=anchor, stage="fill_invert",
    )  # fmt: skip
    return inverted, {**info, "gap_before": gap_before}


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
