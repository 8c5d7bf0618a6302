"""Stage 7, the bake of a look: its decoded views and fill views fitted into the output texture (the
fit itself is :func:`engine.geometry.bake.fit_texture`), a scene's textures per material in its own UVs,
and the look's quality figures."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn.functional as F

from engine.chunks import MemoryBudget
from engine.geometry.bake import BakeResult, fit_texture
from engine.geometry.cameras import Camera
from engine.geometry.project import psnr, sample_texture
from engine.geometry.raster import GLContext, rasterize, rasterize_uv
from engine.geometry.render import as_stored
from engine.geometry.scene_uv import ATLAS, UNTEXTURED, SceneUV
from engine.meshdata import Mesh
from engine.pipeline.context import JobContext
from engine.pipeline.fill_plan import grid_size, grid_weights, seen_by, soft_mask
from engine.pipeline.progress import Progress
from engine.pipeline.selection import material_sources
from engine.pipeline.types import FillOutcome, Inverted, JobGeometry, LookOutcome, surfaces

MAX_SHARED_OVERLAP = 0.02  # share of texels two materials' own UVs may both cover and still share a texture


@dataclass(frozen=True)
class BakeViews:
    """The views a look bakes, the job's ``main`` views first and then its fill views: their cameras,
    images (N, 3, H, W) on the backend's device, uv buffers (N, H, W, 2) and weights (N, H, W)."""

    cameras: list[Camera]
    images: torch.Tensor
    uv: torch.Tensor
    weights: torch.Tensor
    main: int

    @classmethod
    def of(cls, geo: JobGeometry, views: torch.Tensor, fill: FillOutcome) -> BakeViews:
        """A look's decoded ``views`` (N, 3, H, W, on the device) and its fill's views."""
        if not fill.cameras:
            return cls(list(geo.cameras), views, geo.img_buf.uv, geo.img_w, len(geo.cameras))
        images = torch.cat([views, fill.views.to(views.device)])
        uv, weights = torch.cat([geo.img_buf.uv, fill.uv]), torch.cat([geo.img_w, fill.weights])
        return cls(list(geo.cameras) + fill.cameras, images, uv, weights, len(geo.cameras))


def bake_look(ctx: JobContext, geo: JobGeometry, inverted: Inverted, fill: FillOutcome) -> LookOutcome:
    """Stage 7 for one look: the bake of its views and fill views (on the backend's device, within the
    memory budget, with progress through each fit); its metrics."""
    memory, scene_uv, device = ctx.memory, geo.scene_uv, ctx.device
    views = inverted.views.to(device)
    baking = BakeViews.of(geo, views, fill)
    base = memory.begin_measure()
    steps = FitSteps(
        ctx.progress, fits=(2 if fill.cameras else 1) + (scene_fits(scene_uv) if scene_uv else 0)
    )
    texture, observed = fit_keeping_main(
        baking.images,
        baking.uv.to(device),
        baking.weights.to(device),
        ctx.params.texture_size,
        geo.charts.to(device),
        baking.main,
        memory=memory,
        steps=steps,
    )
    texture, observed = texture.cpu(), observed.cpu()
    # a glTF scene also gets its textures in its output UVs: per material, and the shared atlas
    material_textures, atlas_texture, material_report = {}, None, []
    if scene_uv is not None:
        material_textures, atlas_texture, material_report = bake_scene(
            ctx, geo, baking, fallback=texture, steps=steps
        )
    memory.record("bake", peak_above_start_bytes=memory.end_measure(base))
    views = views.cpu()
    metrics = look_metrics(ctx, geo, inverted, fill, views, texture, observed, material_report)
    ctx.progress("bake", 1, 1)
    return LookOutcome(
        surfaces(texture, material_textures, atlas_texture),
        views,
        fill.cameras,
        fill.views.cpu() if fill.views is not None else None,
        metrics,
    )


def look_metrics(
    ctx: JobContext,
    geo: JobGeometry,
    inverted: Inverted,
    fill: FillOutcome,
    views: torch.Tensor,
    texture: torch.Tensor,
    observed: torch.Tensor,
    material_report: list[dict],
) -> dict:
    """A look's figures in metrics.json, from its baked ``texture`` (3, T, T) and ``observed`` (T, T)
    texels, its ``views`` (N, 3, H, W) on the CPU and its materials' report."""
    mesh, scene_uv, uv_report, charts = geo.source, geo.scene_uv, geo.uv_report, geo.charts
    reproj = sample_texture(texture, geo.img_buf.uv)
    chart_texels = int(charts.sum())
    fill_metrics = fill.metrics(geo.selection.face_material, material_report)
    return {
        "coverage": float((observed & charts).sum()) / chart_texels if chart_texels else 0.0,
        "coverage_before_fill": fill.coverage_before,
        "visible_coverage": fill_metrics.pop("visible_coverage"),
        "visible_coverage_after_fill": fill_metrics.pop("visible_coverage_after_fill"),
        "fill": fill_metrics,
        "cross_view_spread": inverted.spread,
        "cross_view_spread_before_inversion": inverted.spread_before,
        "seam": seam_figure(geo.target, texture),
        "reprojection_psnr_db": psnr(reproj, views, geo.img_w > 0),
        "latent_texture_size": geo.latent_size,
        "inversion": inverted.inversion,
        "memory": ctx.memory.report(),
        "uv": {
            "mode": uv_report.mode,
            "method": uv_report.method,
            "charts": uv_report.charts,
            "utilization": uv_report.utilization,
            "overlap": uv_report.overlap,
        },
        "materials": material_report,
        "primitives": scene_uv.report(mesh.scene) if mesh.scene is not None else [],
        "scene_atlas": asdict(scene_uv.atlas) if scene_uv is not None and scene_uv.atlas else None,
        "views": [
            {"label": c.label, "azimuth": c.azimuth, "elevation": c.elevation, "weight": c.weight}
            for c in geo.cameras
        ],
    }


def bake_scene(
    ctx: JobContext,
    geo: JobGeometry,
    baking: BakeViews,
    *,
    fallback: torch.Tensor,
    steps: FitSteps | None = None,
) -> tuple[dict[int, torch.Tensor], torch.Tensor | None, list[dict]]:
    """The textures of a glTF scene or a multi-material OBJ, baked from a look's views (``baking``) in
    its output UVs (``geo.scene_uv``): one per material (glTF material, or OBJ slot) for the faces that
    keep their own UVs, one shared atlas for a scene's unwrapped primitives. Instances of a mesh share
    its texels, so every place a primitive is seen counts. A texture no view saw is filled with the
    mean colour of ``fallback`` (the diffusion's atlas). The fill views among them keep to what they
    paint (:func:`fit_keeping_main`).

    Returns ({material: (3, size, size) uint8 CPU texture}, the atlas (the same) or None, a report per
    material). Each finished texture is kept as the outputs write it (uint8), so a scene of many
    materials holds a quarter of their float32 bytes until the export."""
    glctx, mesh, plan, memory, size = ctx.glctx, geo.source, geo.scene_uv, ctx.memory, ctx.params.texture_size
    cameras, views, weights, main = baking.cameras, baking.images, baking.weights, baking.main
    names, faces_of, why = material_sources(mesh, plan, geo.selection.chosen)
    device = views.device
    valid = mesh.valid_faces()
    f = mesh.num_faces
    verts = mesh.normalized_vertices()[mesh.faces].reshape(-1, 3)
    corners = np.arange(3 * f, dtype=np.int64).reshape(f, 3)
    uv = plan.corner_uv.reshape(-1, 2)
    drawn = valid & (plan.face_target != UNTEXTURED)
    # every valid face is drawn, so untextured parts still hide what lies behind them
    buf = rasterize(glctx, verts, corners, cameras, views.shape[-1], uv=uv, face_mask=valid)
    face_id = buf.face_id

    def bake(faces: np.ndarray) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        pick = torch.from_numpy(faces)[face_id.clamp_min(0)] & (face_id >= 0)
        w = weights * pick.to(weights.dtype)
        charts = rasterize_uv(glctx, uv, corners[faces], size).mask
        tex, observed = fit_keeping_main(
            views, buf.uv.to(device), w.to(device), size, charts.to(device), main, memory=memory, steps=steps
        )
        observed, tex = observed.cpu() & charts, tex.cpu()
        if not observed.any():
            tex = fallback.mean(dim=(1, 2), keepdim=True).expand(-1, size, size).contiguous()
        return as_stored(tex), observed, charts

    textures: dict[int, torch.Tensor] = {}
    atlas, atlas_seen = None, None
    if (drawn & (plan.face_target == ATLAS)).any():
        atlas, atlas_seen, _ = bake(drawn & (plan.face_target == ATLAS))
    # materials whose own UV layouts do not overlap one another share one texture (as the input's
    # materials often share one image); overlapping ones (each its own 0..1 square) get one each
    kept_of = {m: faces_of(m) & valid & (plan.face_target == m) for m in names}
    kept_of = {m: f for m, f in kept_of.items() if f.any()}
    shared = None
    if len(kept_of) > 1 and layouts_share(glctx, uv, corners, list(kept_of.values())):
        shared = bake(np.logical_or.reduce(list(kept_of.values())))
    report = []
    for m, name in names.items():
        faces = faces_of(m) & valid
        entry = {"material": m, "name": name, "faces": int(faces.sum())}
        if not faces.any():
            report.append({**entry, "textured": False, "reason": "no node of the scene uses it"})
            continue
        kept, atlased = faces & (plan.face_target == m), faces & (plan.face_target == ATLAS)
        if not (kept.any() or atlased.any()):
            report.append({**entry, "textured": False, "reason": why(m)})
            continue
        seen, covered, modes = 0, 0, []
        if kept.any():
            if shared is not None:
                textures[m] = shared[0]
                charts = rasterize_uv(glctx, uv, corners[kept], size).mask
                observed = shared[1] & charts
            else:
                textures[m], observed, charts = bake(kept)
            seen, covered = seen + int(observed.sum()), covered + int(charts.sum())
            modes.append("keep")
        if atlased.any():
            charts = rasterize_uv(glctx, uv, corners[atlased], size).mask
            seen, covered = seen + int((atlas_seen & charts).sum()), covered + int(charts.sum())
            modes.append("unwrap")
        report.append(textured_entry(entry, modes, shared is not None, size, seen, covered))
    return textures, atlas, report


def textured_entry(entry: dict, modes: list[str], shared: bool, size: int, seen: int, covered: int) -> dict:
    """A textured material's entry in the scene's report: how its UVs were made (``modes``), which
    texture it has, and the share of its chart texels the views saw."""
    return {
        **entry,
        "textured": True,
        "uv": "+".join(modes),
        "texture": "+".join(("atlas" if x == "unwrap" else "shared" if shared else "own") for x in modes),
        "texture_size": size,
        "coverage": seen / max(1, covered),
        "seen": seen > 0,
        "filled": seen == 0,
    }


KEEP_MARGIN_CELLS = 2  # grid cells around a fill's paint that take the joint fit (docs/benchmarks.md §18)


def fit_keeping_main(
    views: torch.Tensor,
    uv: torch.Tensor,
    weights: torch.Tensor,
    size: int,
    charts: torch.Tensor,
    main: int | None,
    *,
    memory: MemoryBudget | None = None,
    steps: FitSteps | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The bake of N views (N, 3, H, W) at their uv (N, H, W, 2) and weights (N, H, W) into a (3, S, S)
    texture, where the views from ``main`` on are fill views: the texels no fill view paints, beyond
    ``KEEP_MARGIN_CELLS`` cells of the fill plan's grid, keep the bake of the first ``main`` views
    alone; those nearer take the bake of all of them. A fill view's weights are 0 on what the main
    views saw, but the fit couples texels (its smoothness, the push-pull of what no pixel lands on), so
    without this the fill would still move texels far from any hole. Returns the texture and the (S, S)
    bool observed texels. ``memory``: the budget each fit keeps to; ``steps``: their progress."""

    def fit(n: int | None) -> BakeResult:
        room = memory.room() if memory is not None else None
        if memory is not None:
            memory.settle()
        result = fit_texture(
            views[:n],
            uv[:n],
            weights[:n],
            size,
            chart_mask=charts,
            room=room,
            progress=steps.next_fit() if steps is not None else None,
        )
        if memory is not None:
            memory.record(
                "bake",
                texture_size=size,
                room_bytes=room,
                view_chunk=result.view_chunk,
                row_chunk=result.row_chunk,
                touched_texels=max(result.touched, memory.stages.get("bake", {}).get("touched_texels", 0)),
            )
        return result

    joint = fit(None)
    if main is None or main >= len(views) or not bool((weights[main:] > 0).any()):
        return joint.texture, joint.observed
    alone = fit(main)
    grid = grid_size(size, views.shape[-1])
    painted = seen_by(grid_weights(uv[main:].cpu(), weights[main:].cpu(), grid)).reshape(1, 1, grid, grid)
    m = KEEP_MARGIN_CELLS  # the joint fit a little beyond what the fill paints, where it couples most
    painted = F.max_pool2d(painted.float(), 2 * m + 1, 1, m)[0] > 0
    keep = 1.0 - soft_mask(painted, radius=0.5)
    keep = F.interpolate(keep, size=(size, size), mode="bilinear", align_corners=False)[0].to(joint.texture)
    # keep * alone + (1 - keep) * joint, in place: no more full-size textures than the two fits
    blended = joint.texture.sub_(alone.texture).mul_(keep.neg_().add_(1.0)).add_(alone.texture)
    return blended, joint.observed


class FitSteps:
    """The bake's progress over its fits (the look's texture, its main views alone, a scene's
    materials): each fit reports its own (done, total), shown as a share of ``fits`` slots. A scene
    may run more fits than planned; the slots then grow (the job's fraction never goes back)."""

    def __init__(self, report: Progress, fits: int) -> None:
        self.report, self.fits, self.started = report, max(1, fits), 0
        report("bake", 0, 100 * self.fits)

    def next_fit(self) -> Callable[[int, int], None]:
        k = self.started
        self.started += 1
        self.fits = max(self.fits, self.started)

        def progress(done: int, total: int) -> None:
            self.report("bake", 100 * k + (100 * done) // max(1, total), 100 * self.fits)

        return progress


def scene_fits(plan: SceneUV) -> int:
    """The fits a scene's bake plans: one for the atlas and about one a material that keeps its UVs."""
    targets = set(np.unique(plan.face_target).tolist()) - {UNTEXTURED}
    return max(1, len(targets))


def layouts_share(glctx: GLContext, uv: np.ndarray, corners: np.ndarray, faces: list[np.ndarray]) -> bool:
    """Whether materials' own UV layouts (their ``faces`` (F,) bool each) overlap so little that they can
    share one texture, as an input's materials often share one image (each in its own 0..1 square:
    one texture each)."""
    layers = torch.zeros(512, 512, dtype=torch.uint8)  # how many layouts cover each texel, up to 2
    for f in faces:  # one mask at a time: a file's many materials never stack up
        layers = torch.clamp_max(layers + rasterize_uv(glctx, uv, corners[f], 512).mask.to(torch.uint8), 2)
    covered = int((layers > 0).sum())
    return bool(covered) and int((layers > 1).sum()) / covered <= MAX_SHARED_OVERLAP


def seam_figure(mesh: Mesh, texture: torch.Tensor) -> float:
    """Mean colour jump across UV seams: for mesh edges whose two faces map them to different UVs,
    the mean |difference| of the texture sampled along the edge on each side (0 with no seams).

    Edges are matched by position with one sort (O(F log F));
    :func:`engine.geometry.reference.seam_figure_loop`
    is the plain per-face loop it is tested against."""
    pos = np.round(mesh.vertices / (np.abs(mesh.vertices).max() + 1e-12), 6)
    _, pos_id = np.unique(pos, axis=0, return_inverse=True)
    pos_id = pos_id.reshape(-1)
    edges = np.asarray(mesh.faces, np.int64)[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)  # face order
    pe = pos_id[edges]
    ends = np.where((pe[:, 0] > pe[:, 1])[:, None], edges[:, ::-1], edges)  # lower position id first
    key = np.sort(pe, axis=1)
    order = np.lexsort((np.arange(len(key)), key[:, 1], key[:, 0]))
    ks = key[order]
    starts = np.r_[True, np.any(ks[1:] != ks[:-1], axis=1)] if len(ks) else np.zeros(0, bool)
    rank = np.arange(len(ks)) - np.flatnonzero(starts)[np.cumsum(starts) - 1]
    # the 2nd, 4th, ... edge at one position pairs with the one before it (a non-manifold edge's
    # extra faces pair up in face order)
    second = np.flatnonzero(rank % 2 == 1)
    e1, e2 = ends[order[second - 1]], ends[order[second]]
    uv = mesh.uv
    same = np.isclose(uv[e1], uv[e2]).all(axis=(1, 2))
    e1, e2 = e1[~same], e2[~same]
    if not len(e1):
        return 0.0
    ts = np.array([0.25, 0.5, 0.75])
    sides = np.stack([e1, e2], 1)  # (S, 2, 2): seam, side, end
    a, b = uv[sides[..., 0]], uv[sides[..., 1]]  # (S, 2, 2)
    pts = torch.from_numpy(a[:, :, None] + ts[None, None, :, None] * (b - a)[:, :, None])  # (S, 2, 3, 2)
    vals = sample_texture(texture.double(), pts.reshape(1, -1, 1, 2)).reshape(3, len(e1), 2, len(ts))
    return float((vals[:, :, 0] - vals[:, :, 1]).abs().mean())
