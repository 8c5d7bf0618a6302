"""The paper's pipeline (Alg. 3 with Alg. 2 inside): multi-view MultiDiffusion on a spherical-harmonic
latent texture, GAN inversion in latent space, and the bake. One entry point, :func:`texture_mesh`.

It reads top to bottom: check inputs, then the numbered stages, the denoising loop written out.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
import torch.nn.functional as F

from engine.backends.base import DiffusionBackend, ViewSet, depth_condition
from engine.bake import fit_texture
from engine.cameras import Camera, make_cameras
from engine.chunks import Chunker, MemoryBudget, slices
from engine.errors import CanceledError, ParamError
from engine.fill import (
    candidate_cameras,
    grid_size,
    measure_visibility,
    plan_fill,
    seen_by,
    soft_mask,
    texel_weights,
)
from engine.mesh import Mesh
from engine.params import (
    JOB_STAGES,
    OUTPUT_ARTIFACTS,
    OUTPUT_FORMATS,
    LookSpec,
    TextureParams,
    fill_cap,
    variant_texture_name,
)
from engine.prepare import Prepared, PreparedMismatch, face_materials, prep_key, prepare
from engine.project import SHProjector, SHTexture, psnr, sample_texture, splat, taps, view_weights
from engine.raster import GBuffers, GLContext, rasterize, rasterize_uv
from engine.render import material_colors
from engine.scene_uv import ATLAS, UNTEXTURED, SceneUV
from engine.uv import UVReport

Progress = Callable[[str, int, int], None]
CancelCheck = Callable[[], bool]
MAX_SHARED_OVERLAP = 0.02  # share of texels two materials' own UVs may both cover and still share a texture
STAGES = JOB_STAGES[1:-1]  # the stages texture_mesh reports; the job adds load and export
MIN_AUTO_LATENT = 128  # the paper's smallest latent texture
KEPT_SEED = 0x6B657074  # XORed into a look's seed for its kept pixels' noise


@dataclass(frozen=True)
class TextureResult:
    """A textured mesh.

    mesh: the mesh with the UVs of ``texture`` (input coordinates and face order). texture: (3, T, T)
    float32 in [0, 1]. views: (N, 3, H, W) decoded view images that were baked. cameras: the N views.
    metrics, timings (seconds per stage), uv_report, latent_texture_size. material_textures: for a
    glTF scene, {glTF material index: (3, T, T) texture in its primitives' own UVs} (else empty).
    atlas_texture: (3, T, T), the scene's shared atlas of unwrapped primitives, or None. scene_uv: the
    scene's output UVs per primitive, or a multi-material OBJ's own UVs (None otherwise). source: the
    mesh as loaded (its own UVs). The export writes them into the input document. fill_cameras,
    fill_views: (F, 3, H, W) the fill views that were baked too (none: an empty list and None).
    variants: a job with variants: every look (:class:`Look`), the first being the one in the fields
    above; empty otherwise. chosen_materials: the materials a ``materials`` selection textured (the
    others keep their own), or None (all).
    """

    mesh: Mesh
    texture: torch.Tensor
    views: torch.Tensor
    cameras: list[Camera]
    metrics: dict
    timings: dict
    uv_report: UVReport
    latent_texture_size: int
    params: TextureParams
    backend: dict = field(default_factory=dict)
    material_textures: dict = field(default_factory=dict)
    atlas_texture: torch.Tensor | None = None
    scene_uv: SceneUV | None = None
    source: Mesh | None = None
    fill_cameras: list[Camera] = field(default_factory=list)
    fill_views: torch.Tensor | None = None
    variants: list[Look] = field(default_factory=list)
    chosen_materials: frozenset[int] | None = None


def auto_latent_size(gbuf: GBuffers, mesh: Mesh, utilization: float, texels_per_pixel: float = 2.0) -> int:
    """A latent texture size from the UV layout's texel usage: ``texels_per_pixel`` chart texels per
    on-mesh latent pixel over the surface one view sees (too few texels blur, too many let every view
    go its own way):  T^2 * utilization * (surface share one view sees) = texels_per_pixel * pixels.
    For SD2 (64^2 latents) on a typical atlas this lands between the paper's 128 and 196; it is never
    below 128, under which the paper reports degenerate textures.
    """
    areas = mesh.face_areas()
    total = float(areas.sum()) or 1.0
    seen_share = []
    for i in range(gbuf.num_views):
        ids = torch.unique(gbuf.face_id[i][gbuf.mask[i]]).numpy()
        seen_share.append(float(areas[ids].sum()) / total)
    pixels = float(gbuf.mask.flatten(1).sum(1).float().mean())
    share = max(float(np.mean(seen_share)), 1e-3)
    size = math.sqrt(texels_per_pixel * pixels / max(utilization * share, 1e-3))
    return int(min(2048, max(MIN_AUTO_LATENT, 4 * round(size / 4))))


def _check_cancel(should_cancel: CancelCheck | None) -> None:
    if should_cancel is not None and should_cancel():
        raise CanceledError("the job was canceled")


def view_prompt(prompt: str, label: str, enabled: bool) -> str:
    return f"{prompt}, {label} view" if enabled else prompt


def texture_mesh(
    mesh: Mesh,
    params: TextureParams,
    *,
    backend: DiffusionBackend,
    glctx: GLContext,
    progress: Progress | None = None,
    should_cancel: CancelCheck | None = None,
    memory: MemoryBudget | None = None,
    prepared: Prepared | None = None,
) -> TextureResult:
    """Texture a loaded mesh from a prompt (Alg. 3). Raises :class:`ParamError` for bad parameters,
    :class:`engine.errors.EngineError` subclasses for unusable input, :class:`CanceledError` when
    ``should_cancel`` turns true (checked at every diffusion and inversion step).

    ``memory`` is the job's memory budget on the backend's device (default: the device's "auto"
    budget): with ``view_chunk`` "auto" every batched op over views is chunked to stay within it.
    ``prepared``: stage 1 as :func:`engine.prepare.prepare` made it for this mesh and these parameters
    (maybe on another host); without it, stage 1 runs here."""
    params.check()
    if params.resolution % backend.resolution_multiple:
        raise ParamError(
            f"resolution must be a multiple of {backend.resolution_multiple} for {backend.name}, "
            f"got {params.resolution}"
        )
    report = progress or (lambda stage, step, total: None)
    timings: dict[str, float] = {}
    device = backend.device
    memory = memory or MemoryBudget.for_device(device)
    memory.start()  # the manifest's peak is this job's, not the resident worker's

    # 1. UVs: the materials check and both layouts (done by the preparation step when it ran apart)
    if prepared is None:
        prepared = prepare(mesh, params, glctx=glctx, progress=report, should_cancel=should_cancel)
    elif prepared.key != prep_key(params):
        raise PreparedMismatch("prepared was made for other UV or material parameters")
    target, uv_report, scene_uv = prepared.target(mesh), prepared.uv_report, prepared.scene_uv
    chosen = None if prepared.chosen is None else set(prepared.chosen)
    valid = target.valid_faces()
    timings["uv"] = prepared.seconds  # where it ran, here or on a preparation host

    # 2. cameras
    t0 = time.perf_counter()
    report("cameras", 0, 1)
    cameras = make_cameras(
        params.views, params.camera_layout, angles=params.angles, front_weight=params.front_weight
    )
    timings["cameras"] = time.perf_counter() - t0

    # 3. rasterize at image and latent resolution; weights
    t0 = time.perf_counter()
    report("rasterize", 0, 1)
    latent_res = params.resolution // backend.vae_scale_factor
    verts = target.normalized_vertices()
    img_buf = rasterize(glctx, verts, target.faces, cameras, params.resolution, uv=target.uv, face_mask=valid)
    lat_buf = rasterize(glctx, verts, target.faces, cameras, latent_res, uv=target.uv, face_mask=valid)
    view_w = [c.weight for c in cameras]
    img_w = view_weights(
        img_buf.normal, img_buf.mask, img_buf.view_dirs, power=params.weight_power, view_weight=view_w
    )
    lat_w = view_weights(
        lat_buf.normal, lat_buf.mask, lat_buf.view_dirs, power=params.weight_power, view_weight=view_w
    )
    charts = rasterize_uv(glctx, target.uv, target.faces[valid], params.texture_size).mask
    depth = depth_condition(img_buf.depth, img_buf.mask, latent_res).to(device)
    latent_size = (
        auto_latent_size(lat_buf, target, uv_report.utilization)
        if params.latent_texture_size == "auto"
        else int(params.latent_texture_size)
    )
    known = None
    if chosen is not None:
        kept = ~np.isin(face_materials(mesh), sorted(chosen))
        if kept.any():
            known = _kept_pixels(backend, glctx, mesh, kept, cameras, params, memory, latent_res)
    timings["rasterize"] = time.perf_counter() - t0

    # 4. diffuse: MultiDiffusion on the SH latent texture, every look together
    t0 = time.perf_counter()
    looks = params.look_specs()
    latents_all = multiview_diffusion(
        backend,
        glctx,
        params,
        cameras,
        lat_buf,
        lat_w,
        depth,
        latent_size,
        report,
        should_cancel,
        memory,
        looks=looks,
        variant_alpha=params.variant_alpha,
        known=known,
    )
    timings["diffuse"] = time.perf_counter() - t0

    del known
    chosen_faces = np.isin(face_materials(mesh), sorted(chosen)) if chosen is not None else None
    geometry = _Geometry(target, cameras, img_buf, img_w, charts, latent_size, chosen_faces)
    n, nl = len(cameras), len(looks)
    own = [
        params.model_copy(update={"prompt": x.prompt, "negative_prompt": x.negative_prompt, "seed": x.seed})
        for x in looks
    ]

    def of_look(j: int) -> Progress:
        """The progress of look ``j`` of ``nl`` as one stage's progress over every look."""
        return lambda stage, i, total: report(stage, j * total + i, nl * total)

    # 5. invert (Alg. 2), each look: make its decoded views agree in texture space
    t0 = time.perf_counter()
    inverted = []
    for j in range(nl):
        x = _invert_look(
            backend, own[j], geometry, latents_all[j * n : (j + 1) * n], of_look(j), should_cancel, memory
        )
        # several looks wait on the host, so the device holds one look's views at a time
        inverted.append(dataclasses.replace(x, views=x.views.cpu()) if nl > 1 else x)
    del latents_all
    timings["invert"] = time.perf_counter() - t0

    # 6. fill, each look: extra views paint what the job's views missed but some exterior camera sees
    t0 = time.perf_counter()
    fill_cache: dict = {}
    fills = []
    for j in range(nl):
        f = _fill_look(
            backend,
            glctx,
            own[j],
            geometry,
            inverted[j].views.to(backend.device),
            of_look(j),
            should_cancel,
            memory,
            fill_cache,
        )
        if nl > 1 and f.views is not None:
            f = dataclasses.replace(f, views=f.views.cpu())
        fills.append(f)
    if fill_cap(params) > 0:
        timings["fill"] = time.perf_counter() - t0

    # 7. bake, each look: its decoded views (and fill views) into its textures (on the backend's device)
    t0 = time.perf_counter()
    done = [
        _bake_look(
            backend,
            glctx,
            own[j],
            mesh,
            scene_uv,
            uv_report,
            geometry,
            inverted[j],
            fills[j],
            of_look(j),
            memory,
        )
        for j in range(nl)
    ]
    timings["bake"] = time.perf_counter() - t0
    first = done[0]
    metrics = {**first.metrics, "memory": memory.report()}  # the job's peak, every look's work in it
    if params.variants:
        metrics = {
            **metrics,
            "variant_alpha": params.variant_alpha,
            "variants": [
                {"name": look.name, "prompt": look.prompt, "seed": look.seed, **_look_figures(d.metrics)}
                for look, d in zip(looks, done, strict=True)
            ],
        }
    variants = (
        [
            Look(
                look.name,
                look.prompt,
                look.seed,
                d.texture,
                d.views,
                d.material_textures,
                d.atlas_texture,
                d.fill_views,
            )
            for look, d in zip(looks, done, strict=True)
        ]
        if params.variants
        else []
    )
    return TextureResult(
        target,
        first.texture,
        first.views,
        cameras,
        metrics,
        timings,
        uv_report,
        latent_size,
        params,
        backend.describe(),
        first.material_textures,
        first.atlas_texture,
        scene_uv,
        mesh,
        first.fill_cameras,
        first.fill_views,
        variants,
        frozenset(chosen) if chosen is not None else None,
    )


LOOK_FIGURES = (
    "coverage",
    "visible_coverage",
    "visible_coverage_after_fill",
    "cross_view_spread",
    "cross_view_spread_before_inversion",
    "seam",
    "reprojection_psnr_db",
)


def _look_figures(metrics: dict) -> dict:
    """A look's own entry in metrics.json's ``variants``: its quality figures and material report."""
    out = {k: metrics.get(k) for k in LOOK_FIGURES}
    out["inversion"] = metrics.get("inversion")
    out["materials"] = metrics.get("materials")
    out["fill_views"] = len((metrics.get("fill") or {}).get("views") or [])
    return out


@dataclass(frozen=True)
class Look:
    """One look of a job with variants. texture: (3, T, T); views: (N, 3, H, W) the decoded views;
    material_textures, atlas_texture: as :class:`TextureResult`'s, for this look; fill_views:
    (F, 3, H, W) or None."""

    name: str
    prompt: str
    seed: int
    texture: torch.Tensor
    views: torch.Tensor
    material_textures: dict
    atlas_texture: torch.Tensor | None
    fill_views: torch.Tensor | None


@dataclass(frozen=True)
class _Geometry:
    """What every look shares: the target mesh with the diffusion's UVs, the N cameras, the image
    G-buffers (N views at H x W) and their bake weights (N, H, W), the (T, T) chart mask, the latent
    texture size, and with a ``materials`` selection its faces."""

    target: Mesh
    cameras: list[Camera]
    img_buf: GBuffers
    img_w: torch.Tensor
    charts: torch.Tensor
    latent_size: int
    chosen_faces: np.ndarray | None = None  # (F,) bool: a materials selection's faces


@dataclass(frozen=True)
class _LookOutcome:
    texture: torch.Tensor
    views: torch.Tensor
    material_textures: dict
    atlas_texture: torch.Tensor | None
    fill_cameras: list[Camera]
    fill_views: torch.Tensor | None
    metrics: dict


@dataclass(frozen=True)
class _Inverted:
    """A look after stage 5: its decoded views (N, 3, H, W) on the device, the spreads, the report."""

    views: torch.Tensor
    spread: float
    spread_before: float
    inversion: dict


def _invert_look(
    backend: DiffusionBackend,
    params: TextureParams,
    geo: _Geometry,
    latents: torch.Tensor,
    report: Progress,
    should_cancel: CancelCheck | None,
    memory: MemoryBudget,
) -> _Inverted:
    """Stage 5 for one look's final latents (N, C, h, w): decode, GAN inversion (Alg. 2), decode."""
    device = backend.device
    img_buf, img_w, cameras = geo.img_buf, geo.img_w, geo.cameras
    # 5. invert (Alg. 2): make the decoded views agree in texture space
    n = len(cameras)
    texels = ViewTexels(img_buf.uv, img_w, params.invert_texture_size, device)
    decoder = Chunker(n, params.view_chunk, device, budget=memory, stage="decode")
    spreader = Chunker(n, params.view_chunk, device, budget=memory, stage="spread")
    decoded_before = decode_views(backend, latents, decoder)
    spread_before = cross_view_spread(decoded_before, texels, spreader)
    inversion: dict = {"steps_run": 0}
    if params.invert and params.invert_steps > 0:
        latents, inversion = gan_inversion(
            backend, latents, texels, params, report, should_cancel, initial=decoded_before, memory=memory
        )
        views = decode_views(backend, latents, decoder)
    else:
        views = decoded_before
    spread = cross_view_spread(views, texels, spreader)
    return _Inverted(views, spread, spread_before, inversion)


def _fill_look(
    backend: DiffusionBackend,
    glctx: GLContext,
    params: TextureParams,
    geo: _Geometry,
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
        only_faces=geo.chosen_faces,
    )


def _bake_look(
    backend: DiffusionBackend,
    glctx: GLContext,
    params: TextureParams,
    mesh: Mesh,
    scene_uv: SceneUV | None,
    uv_report: UVReport,
    geo: _Geometry,
    inverted: _Inverted,
    fill: FillOutcome,
    report: Progress,
    memory: MemoryBudget,
) -> _LookOutcome:
    """Stage 7 for one look: the bake of its views and fill views; its metrics."""
    device = backend.device
    target, cameras, img_buf, img_w, charts = geo.target, geo.cameras, geo.img_buf, geo.img_w, geo.charts
    latent_size = geo.latent_size
    views, spread, spread_before, inversion = (
        inverted.views.to(device),
        inverted.spread,
        inverted.spread_before,
        inverted.inversion,
    )
    all_cameras = list(cameras) + fill.cameras
    all_views, all_uv, all_w = views, img_buf.uv, img_w
    if fill.cameras:
        all_views = torch.cat([views, fill.views.to(views.device)])
        all_uv, all_w = torch.cat([img_buf.uv, fill.uv]), torch.cat([img_w, fill.weights])

    # 7. bake the decoded views (and the fill views) into the output texture (on the backend's device)
    report("bake", 0, 1)
    baked = fit_texture(
        all_views, all_uv.to(device), all_w.to(device), params.texture_size, chart_mask=charts.to(device)
    )
    texture, observed = baked.texture.cpu(), baked.observed.cpu()
    # a glTF scene also gets its textures in its output UVs: per material, and the shared atlas
    material_textures, atlas_texture, material_report = {}, None, []
    if scene_uv is not None:
        material_textures, atlas_texture, material_report = bake_scene(
            glctx,
            mesh,
            scene_uv,
            all_cameras,
            all_views,
            all_w,
            params.texture_size,
            fallback=texture,
            chosen=None
            if geo.chosen_faces is None
            else set(np.unique(face_materials(mesh)[geo.chosen_faces]).tolist()),
        )
    views = views.cpu()

    reproj = sample_texture(texture, img_buf.uv)
    chart_texels = int(charts.sum())
    fill_metrics = fill.metrics(target, material_report)
    metrics = {
        "coverage": float((observed & charts).sum()) / chart_texels if chart_texels else 0.0,
        "coverage_before_fill": fill.coverage_before,
        "visible_coverage": fill_metrics.pop("visible_coverage"),
        "visible_coverage_after_fill": fill_metrics.pop("visible_coverage_after_fill"),
        "fill": fill_metrics,
        "cross_view_spread": spread,
        "cross_view_spread_before_inversion": spread_before,
        "seam": seam_figure(target, texture),
        "reprojection_psnr_db": psnr(reproj, views, img_w > 0),
        "latent_texture_size": latent_size,
        "inversion": inversion,
        "memory": memory.report(),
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
            for c in cameras
        ],
    }
    return _LookOutcome(
        texture,
        views,
        material_textures,
        atlas_texture,
        fill.cameras,
        fill.views.cpu() if fill.views is not None else None,
        metrics,
    )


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

    def metrics(self, mesh: Mesh, material_report: list[dict]) -> dict:
        """metrics.json's visibility figures and ``fill`` section; adds each material's own visible
        coverage to its entry of ``material_report``."""
        if self.visible is None:
            return {"visible_coverage": None, "visible_coverage_after_fill": None, **self.info, "views": []}
        total = max(1, int(self.visible.sum()))
        before = int(self.seen_before.sum()) / total
        after = int(self.seen_after.sum()) / total
        cell_mat = torch.full_like(self.cell_face, -1)
        inside = self.cell_face >= 0
        cell_mat[inside] = torch.from_numpy(face_materials(mesh))[self.cell_face[inside]]
        for entry in material_report:
            cells = self.visible & (cell_mat == int(entry["material"]))
            n = int(cells.sum())
            entry["visible_texels"] = n
            entry["visible_coverage"] = int((self.seen_before & cells).sum()) / n if n else None
            entry["visible_coverage_after_fill"] = int((self.seen_after & cells).sum()) / n if n else None
        return {"visible_coverage": before, "visible_coverage_after_fill": after, **self.info}


def _kept_pixels(
    backend: DiffusionBackend,
    glctx: GLContext,
    mesh: Mesh,
    kept: np.ndarray,
    cameras: list[Camera],
    params: TextureParams,
    memory: MemoryBudget | None,
    latent_res: int,
) -> KnownPixels:
    """The main views' known pixels for a ``materials`` selection: the ``kept`` faces (F,) bool with
    their own materials (the input's textures and factors, in its own UVs), encoded, with a mask
    softened by a Gaussian of one latent pixel. Every look draws its own noise for them."""
    device = backend.device
    res, scale = params.resolution, backend.vae_scale_factor
    n = len(cameras)
    buf = rasterize(
        glctx, mesh.normalized_vertices(), mesh.faces, cameras, res, uv=mesh.uv, face_mask=mesh.valid_faces()
    )
    colors = material_colors(mesh, buf)
    kept_t = torch.from_numpy(kept)
    hard_all = buf.mask & kept_t[buf.face_id.clamp_min(0)]
    soft = torch.zeros(n, 1, res, res)

    def encode(s: slice) -> torch.Tensor:
        on, hard = buf.mask[s].to(device), hard_all[s].to(device)
        soft[s] = soft_mask(hard, radius=float(max(1, scale)), within=on).cpu()
        images = torch.where(hard[:, None], colors[s].to(device), 0.5)
        return backend.encode(images).float()

    encoder = Chunker(n, params.view_chunk, device, budget=memory, stage="known_encode")
    with torch.no_grad():
        latents = encoder.map(encode)
    lat_mask = F.avg_pool2d(soft, scale) if scale > 1 else soft
    noise = []
    for look in params.look_specs():
        # its own stream: seed + 1 and seed + 2 + g are the fill's
        gen = torch.Generator(device=device).manual_seed(look.seed ^ KEPT_SEED)
        noise.append(torch.randn(latents.shape, generator=gen, device=device))
    return KnownPixels(latents, lat_mask.to(device), torch.cat(noise))


def _known_pixels(
    backend: DiffusionBackend,
    gbuf: GBuffers,
    texture: torch.Tensor,
    observed: torch.Tensor,
    params: TextureParams,
    memory: MemoryBudget | None,
    gen: torch.Generator,
) -> tuple[KnownPixels, torch.Tensor]:
    """The fill views' known pixels: the main pass's texture where it was observed, encoded, with a
    mask softened by a Gaussian of one latent pixel. Returns them and the soft mask at image
    resolution (F, 1, H, W) on the CPU."""
    device = backend.device
    n, h = gbuf.num_views, gbuf.resolution
    scale = backend.vae_scale_factor
    texture, seen_map = texture.to(device), observed.to(device, torch.float32)[None]
    soft = torch.zeros(n, 1, h, h)

    def encode(s: slice) -> torch.Tensor:
        # per chunk of views, so the taps and images stay within the job's memory budget
        uv, on = gbuf.uv[s].to(device), gbuf.mask[s].to(device)
        hard = on & (sample_texture(seen_map, uv)[:, 0] > 0.5)
        part = soft_mask(hard, radius=float(max(1, scale)), within=on)
        soft[s] = part.cpu()  # by slice: a chunk retried after an out-of-memory writes the same rows
        images = torch.where(on[:, None], sample_texture(texture, uv), 0.5)
        return backend.encode(images).float()

    encoder = Chunker(n, params.view_chunk, device, budget=memory, stage="fill_encode")
    with torch.no_grad():
        latents = encoder.map(encode)
    lat_mask = F.avg_pool2d(soft, scale) if scale > 1 else soft
    noise = torch.randn(latents.shape, generator=gen, device=device)
    return KnownPixels(latents, lat_mask.to(device), noise), soft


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
    res, power = params.resolution, params.weight_power
    size = grid_size(params.texture_size, params.resolution)
    latent_res = res // backend.vae_scale_factor
    verts, valid = target.normalized_vertices(), target.valid_faces()
    report("fill", 0, 1)
    seconds: dict[str, float] = {}
    clock = time.perf_counter()

    def lap(name: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        seconds[name] = seconds.get(name, 0.0) + now - clock
        clock = now

    cache = {} if cache is None else cache
    if "plan" not in cache:
        # a. visibility
        vis = measure_visibility(
            glctx, target, candidate_cameras(params.fill_candidates, cameras), res, size, power
        )
        seen = seen_by(texel_weights(img_buf, size, power)) & vis.visible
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
        cache.update(vis=vis, seen=seen, cell_face=cell_face, plan=plan)
    vis, seen, cell_face, plan = cache["vis"], cache["seen"], cache["cell_face"], cache["plan"]
    info = {
        "mode": params.fill_mode,
        "cap": fill_cap(params),
        "target": params.fill_target,
        "candidates": len(vis.candidates),
        "grid": size,
        "visible_texels": vis.count,
        "stopped": plan.reason,
        "latent_texture_sizes": [],
    }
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
    lap("known_bake")
    # d. paint them
    groups = [plan.cameras] if params.fill_mode == "joint" else [[c] for c in plan.cameras]
    groups = [g for g in groups if g]
    gen = torch.Generator(device=device).manual_seed(params.seed + 1)
    total = max(1, len(groups) * params.steps)
    done_views, done_uv, done_w = [], [], []
    for g, cams in enumerate(groups):
        _check_cancel(should_cancel)
        fb = rasterize(glctx, verts, target.faces, cams, res, uv=target.uv, face_mask=valid)
        known, soft = _known_pixels(backend, fb, texture, observed, params, memory, gen)
        lap("encode")
        lat_buf = rasterize(glctx, verts, target.faces, cams, latent_res, uv=target.uv, face_mask=valid)
        lat_w = view_weights(lat_buf.normal, lat_buf.mask, lat_buf.view_dirs, power=power)
        depth = depth_condition(fb.depth, fb.mask, latent_res).to(device)
        # a zoomed view puts more pixels on each texel: its latent texture is finer by the zoom
        zoom = max(cameras[0].half_extent / c.half_extent for c in cams) if cameras else 1.0
        fill_latent = int(min(2048, max(latent_size, 4 * round(latent_size * zoom / 4))))
        offset = g * params.steps
        latents = multiview_diffusion(
            backend,
            glctx,
            params,
            cams,
            lat_buf,
            lat_w,
            depth,
            fill_latent,
            lambda _s, i, _n, offset=offset: report("fill", offset + i, total),
            should_cancel,
            memory,
            known=known,
            seed=params.seed + 2 + g,  # the known noise draws from seed + 1
            stage="fill",
        )
        lap("diffuse")
        info["latent_texture_sizes"].append(fill_latent)
        decoder = Chunker(len(cams), params.view_chunk, device, budget=memory, stage="fill_decode")
        done_views.append(decode_views(backend, latents, decoder))
        lap("decode")
        done_uv.append(fb.uv)
        # e. the fill view's own weight only where the main pass's texture was not kept
        w = view_weights(fb.normal, fb.mask, fb.view_dirs, power=power) * (1.0 - soft[:, 0])
        done_w.append(w)
        if params.fill_mode == "sequential" and g < len(groups) - 1:
            baked = fit_texture(
                torch.cat([views, *[v.to(views.device) for v in done_views]]),
                torch.cat([img_buf.uv, *done_uv]).to(device),
                torch.cat([img_w, *done_w]).to(device),
                params.texture_size,
                chart_mask=charts_d,
            )
            texture, observed = baked.texture, baked.observed
            lap("known_bake")
    report("fill", total, total)
    fill_views = torch.cat(done_views) if done_views else None
    fill_uv = torch.cat(done_uv) if done_uv else None
    fill_w = torch.cat(done_w) if done_w else None
    after = seen.clone()
    if fill_w is not None:
        painted = torch.zeros(len(plan.cameras), size * size)
        for i in range(len(plan.cameras)):
            sel = fill_w[i] > 0
            if bool(sel.any()):
                painted[i] = splat(fill_w[i][sel][None], taps(fill_uv[i][sel], size, "bilinear"))[0]
        after |= seen_by(painted) & vis.visible
    info["views"] = [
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
    lap("report")
    info["seconds"] = seconds
    info["unet_calls"] = len(plan.cameras) * params.steps  # view-steps, each 2 batch rows with CFG
    return FillOutcome(
        list(plan.cameras),
        fill_views,
        fill_uv,
        fill_w,
        vis.visible,
        seen,
        after,
        cell_face,
        info,
        coverage_before,
    )


def bake_scene(
    glctx: GLContext,
    mesh: Mesh,
    plan: SceneUV,
    cameras: list[Camera],
    views: torch.Tensor,
    weights: torch.Tensor,
    size: int,
    *,
    fallback: torch.Tensor,
    chosen: frozenset[int] | set[int] | None = None,
) -> tuple[dict[int, torch.Tensor], torch.Tensor | None, list[dict]]:
    """The textures of a glTF scene or a multi-material OBJ, baked from the decoded views (N, 3, H, W)
    in its output UVs (``plan``): one per material (glTF material, or OBJ slot) for the faces that keep
    their own UVs, one shared atlas for a scene's unwrapped primitives. Instances of a mesh share its
    texels, so every place a primitive is seen counts. A texture no view saw is filled with the mean
    colour of ``fallback`` (the diffusion's atlas).

    Returns ({material: (3, size, size) float32 CPU texture}, the atlas or None, a report per
    material)."""
    scene = mesh.scene
    if scene is not None:
        names = {m: scene.material_names.get(m, str(m)) for m in scene.materials}
        faces_of = scene.material_faces

        def why(m: int) -> str:
            prims = (k for k, p in enumerate(scene.primitives) if p.material == m)
            return "; ".join(sorted({plan.primitives[k].reason for k in prims}))
    else:
        names = {i: material.name for i, material in enumerate(mesh.materials)}

        def faces_of(m: int) -> np.ndarray:
            return mesh.face_material == m

        def why(m: int) -> str:
            if chosen is not None and m not in chosen:
                return "its material is not among the materials asked for"
            return "its faces have no texture coordinates"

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
        baked = fit_texture(views, buf.uv.to(device), w.to(device), size, chart_mask=charts.to(device))
        observed = baked.observed.cpu() & charts
        tex = baked.texture.cpu()
        if not observed.any():
            tex = fallback.mean(dim=(1, 2), keepdim=True).expand(-1, size, size).contiguous()
        return tex, observed, charts

    textures: dict[int, torch.Tensor] = {}
    atlas, atlas_seen = None, None
    if (drawn & (plan.face_target == ATLAS)).any():
        atlas, atlas_seen, _ = bake(drawn & (plan.face_target == ATLAS))
    # materials whose own UV layouts do not overlap one another share one texture (as the input's
    # materials often share one image); overlapping ones (each its own 0..1 square) get one each
    kept_of = {m: faces_of(m) & valid & (plan.face_target == m) for m in names}
    kept_of = {m: f for m, f in kept_of.items() if f.any()}
    shared = None
    if len(kept_of) > 1:
        masks = torch.stack([rasterize_uv(glctx, uv, corners[f], 512).mask for f in kept_of.values()])
        layers = masks.sum(0)
        covered = int((layers > 0).sum())
        if covered and int((layers > 1).sum()) / covered <= MAX_SHARED_OVERLAP:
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
        report.append(
            {
                **entry,
                "textured": True,
                "uv": "+".join(modes),
                "texture": "+".join(
                    ("atlas" if x == "unwrap" else "shared" if shared is not None else "own") for x in modes
                ),
                "texture_size": size,
                "coverage": seen / max(1, covered),
                "seen": seen > 0,
                "filled": seen == 0,
            }
        )
    return textures, atlas, report


def multiview_diffusion(
    backend: DiffusionBackend,
    glctx: GLContext,
    params: TextureParams,
    cameras: list[Camera],
    lat_buf: GBuffers,
    lat_w: torch.Tensor,
    depth: torch.Tensor,
    latent_size: int,
    report: Progress,
    should_cancel: CancelCheck | None,
    memory: MemoryBudget | None = None,
    *,
    known: KnownPixels | None = None,
    seed: int | None = None,
    stage: str = "diffuse",
    looks: list[LookSpec] | None = None,
    variant_alpha: float = 0.0,
) -> torch.Tensor:
    """Alg. 3's loop: render U per view, one guided UNet call over the views (in chunks of views that
    fit ``memory``), a scheduler step per view, back-project and solve the SH least squares. Everything
    stays on the backend's device, in float32 (the UNet runs in the model's dtype inside the backend);
    the timesteps go to the device once, so the loop makes no host-to-device copy per UNet call.

    ``looks`` (a job with variants): L looks denoised together, one SH latent texture each, their
    L x N views through the same chunked UNet calls; each look draws from its own seed, so with
    ``variant_alpha`` 0 a look is what a job of its own would make. ``variant_alpha`` > 0 is Alg. 1's
    joint update: every look starts from the first look's noise, and after every step each look's
    texture moves that share of the way to the looks' mean.

    ``known`` (the fill pass): before every UNet call the known pixels' latents are replaced by the
    known rendering's latents noised to that step, and the result ends on them (blended latent
    diffusion), so only the unknown pixels are generated, to match. ``seed`` (default: the job's) seeds
    the draws of a single look; ``stage`` names the progress reports. Returns the views' final latents
    (L x N, C, h, w), look by look."""
    if looks is None:
        looks = [
            LookSpec("", params.prompt or "", params.negative_prompt, params.seed if seed is None else seed)
        ]
    n, c, nl = len(cameras), backend.latent_channels, len(looks)
    h = lat_buf.resolution
    device = backend.device
    mask = lat_buf.mask[:, None].to(device)
    depth = depth.to(device)
    rows_depth = depth.repeat(nl, 1, 1, 1) if nl > 1 else depth
    gens = [torch.Generator(device=device).manual_seed(look.seed) for look in looks]
    shared = variant_alpha > 0 and nl > 1
    backend.prepare(
        ViewSet(list(cameras) * nl, h, glctx, tuple(look.prompt for look in looks for _ in cameras))
    )
    # each look's prompts encoded on their own (a batch's size changes a CPU matmul's last bits), laid
    # out as the backends index them: every row's negative, then every row's prompt
    parts = [
        backend.encode_prompts(
            [view_prompt(look.prompt, cam.label, params.view_prompts) for cam in cameras],
            [look.negative_prompt] * n,
        )
        for look in looks
    ]
    embeds = parts[0] if nl == 1 else torch.cat([p[:n] for p in parts] + [p[n:] for p in parts])
    # coupled looks share UNet calls; independent ones keep their own, so each is its own job's result
    unet_stage = "unet" if stage == "diffuse" else f"{stage}_unet"
    unet = Chunker(n * nl if shared else n, params.view_chunk, device, budget=memory, stage=unet_stage)
    # (a chunker measures on its first call: each independent look gets its own, as in its own job)
    own_unet = [unet] + [
        Chunker(n, params.view_chunk, device, budget=memory, stage=unet_stage) for _ in range(nl - 1)
    ]

    scheduler = backend.scheduler
    scheduler.set_timesteps(params.steps)
    sigma0 = float(getattr(scheduler, "init_noise_sigma", 1.0))
    order = params.sh_order
    k = (order + 1) ** 2

    def randn(gen: torch.Generator, *shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=gen, device=device)

    def texture_noise(gen: torch.Generator) -> SHTexture:
        """Gaussian noise in texture space as order-0 SH, so every view sees the same noise."""
        coeffs = torch.zeros(k, c, latent_size, latent_size, device=device)
        coeffs[0] = randn(gen, c, latent_size, latent_size) * (2.0 * math.sqrt(math.pi))
        return SHTexture(coeffs, torch.ones(latent_size, latent_size, device=device))

    projector = SHProjector(
        lat_buf.uv, lat_w, lat_buf.view_dirs, latent_size, order, params.alpha, device=device
    )
    render = projector.render

    us, backgrounds = [], []
    for gen in gens:
        u = texture_noise(gen)
        us.append(SHTexture(u.coeffs * sigma0, u.weight))
        backgrounds.append(randn(gen, n, c, h, h) * sigma0)
    fixed_bg = None
    if params.background == "fixed":
        grey = torch.full((1, 3, h * backend.vae_scale_factor, h * backend.vae_scale_factor), 0.5)
        fixed_bg = backend.encode(grey).to(device)
        bg_noises = [randn(gen, n, c, h, h) for gen in gens]
    if shared:  # Alg. 1: one initial latent for every look
        us, backgrounds = [us[0]] * nl, [backgrounds[0]] * nl
        if fixed_bg is not None:
            bg_noises = [bg_noises[0]] * nl

    def views_of(us: list[SHTexture], backgrounds: list[torch.Tensor]) -> torch.Tensor:
        x = [torch.where(mask, render(u), bg) for u, bg in zip(us, backgrounds, strict=True)]
        return x[0] if nl == 1 else torch.cat(x)

    # the scheduler's own arithmetic stays on host scalars; the UNet gets the device copies
    timesteps = list(scheduler.timesteps)
    on_device = scheduler.timesteps.to(device)
    for i, t in enumerate(timesteps):
        _check_cancel(should_cancel)
        report(stage, i, len(timesteps))
        t_dev = on_device[i]
        # a. every view's latent from its look's shared texture; off-mesh pixels keep their own
        if fixed_bg is not None:
            backgrounds = [
                scheduler.add_noise(fixed_bg.expand(n, -1, -1, -1), noise, t_dev.reshape(1))
                for noise in bg_noises
            ]
        x = views_of(us, backgrounds)
        if known is not None:  # the known pixels, noised to this step
            x = known.blend(x, scheduler, t_dev)
        # b. the guided UNet over all views of all looks (2 x rows with CFG), chunked by rows
        model_in = scheduler.scale_model_input(x, t)

        def predict(s: slice, at: int = 0, model_in=model_in, t_dev=t_dev) -> torch.Tensor:
            rows = slice(at + s.start, at + s.stop)
            return backend.predict_noise(
                model_in[rows], t_dev, embeds, rows_depth[rows], params.guidance_scale, views=rows
            )

        if shared or nl == 1:
            out = unet.map(predict)
        else:
            out = torch.cat([own_unet[j].map(lambda s, at=j * n: predict(s, at)) for j in range(nl)])
        # c. the scheduler step per view (its noise, if any, drawn in texture space too)
        extra = {}
        if params.scheduler == "ddim" and params.eta > 0:
            noise = [torch.where(mask, render(texture_noise(gen)), randn(gen, n, c, h, h)) for gen in gens]
            extra = {"eta": params.eta, "variance_noise": noise[0] if nl == 1 else torch.cat(noise)}
        x_prev = scheduler.step(out, t, x, **extra).prev_sample
        # d. back-project and solve U = (1 - alpha) LSQ_N + alpha LSQ_0, per look
        blocks = list(x_prev.split(n)) if nl > 1 else [x_prev]
        us = [projector.fuse(b) for b in blocks]
        if shared:  # Alg. 1's joint update, in texture space
            mean = torch.stack([u.coeffs for u in us]).mean(0)
            us = [SHTexture((1.0 - variant_alpha) * u.coeffs + variant_alpha * mean, u.weight) for u in us]
        backgrounds = blocks
    report(stage, len(timesteps), len(timesteps))
    final = views_of(us, backgrounds)
    return final if known is None else known.blend(final, None, None)


@dataclass(frozen=True)
class KnownPixels:
    """Pixels of the views being denoised that must come out as they are (the fill pass).

    latents: (N, C, h, w) the known rendering's clean latents. mask: (N, 1, h, w) float in [0, 1]: 1
    known, 0 generated, soft across the edge (both repeated for L looks' L x N rows). noise: (N, C, h,
    w), or (L x N, ...) one per look, the fixed noise that takes the known
    latents to each step (with DDIM's deterministic steps, one draw keeps them on one trajectory).
    """

    latents: torch.Tensor
    mask: torch.Tensor
    noise: torch.Tensor

    def blend(self, x: torch.Tensor, scheduler, t: torch.Tensor | None) -> torch.Tensor:
        """``x`` with the known pixels replaced by their latents noised to step ``t`` (clean: None)."""
        reps = x.shape[0] // self.latents.shape[0]  # several looks: the same known pixels for each
        latents = self.latents.repeat(reps, 1, 1, 1) if reps > 1 else self.latents
        mask = self.mask.repeat(reps, 1, 1, 1) if reps > 1 else self.mask
        z = latents if t is None else scheduler.add_noise(latents, self.noise, t.reshape(1))
        return mask * z + (1.0 - mask) * x


def decode_views(backend: DiffusionBackend, latents: torch.Tensor, chunker: Chunker) -> torch.Tensor:
    """(N, 3, H, W) float32 images of (N, C, h, w) latents, decoded in chunks of views, no grad."""
    with torch.no_grad():
        return chunker.map(lambda s: backend.decode(latents[s], views=s).float())


class ViewTexels:
    """Nearest-texel taps of every weighted pixel of N views, kept on a device, for per-view sums in
    texture space over any chunk of views (the inversion's loss, the cross-view spread).

    texel, weight, view, pixel: (P,) flat texel index, pixel weight, view index and flat pixel index
    within its view, for the P pixels with weight > 0, sorted by view; offsets: N + 1 starts into P.
    total: (S*S,) float32 summed weight per texel over all views. shared: (S*S,) bool, texels that two
    or more views see. size: S.
    """

    def __init__(self, uv: torch.Tensor, weights: torch.Tensor, size: int, device: torch.device) -> None:
        uv, weights = uv.cpu(), weights.cpu()
        n, h, w = weights.shape
        sel = weights > 0
        view, row, col = torch.nonzero(sel, as_tuple=True)
        self.size, self.n, self.pixels = size, n, h * w
        self.texel = taps(uv[sel], size, "nearest").index[:, 0].to(device)
        self.weight = weights[sel].to(device, torch.float32)
        self.view = view.to(device)
        self.pixel = (row * w + col).to(device)
        self.offsets = [0, *torch.cumsum(sel.flatten(1).sum(1), 0).tolist()]
        self.total = torch.zeros(size * size, device=device).index_add_(0, self.texel, self.weight)
        self.weight_sum = float(self.weight.sum())
        cells = size * size
        pairs = torch.unique(self.view * cells + self.texel)  # (view, texel) pairs that occur
        self.shared = torch.bincount(pairs % cells, minlength=cells) >= 2

    def sums(self, images: torch.Tensor, views: slice) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-view weighted sums of ``images`` (n, C, H, W), the views ``views``, differentiable.

        Returns value (n, S*S, C) and weight (n, S*S)."""
        a, b = views.start or 0, views.stop
        lo, hi = self.offsets[a], self.offsets[b]
        local = self.view[lo:hi] - a
        dest = local * (self.size * self.size) + self.texel[lo:hi]
        w = self.weight[lo:hi]
        c = images.shape[1]
        flat = images.permute(0, 2, 3, 1).reshape(-1, c)
        vals = flat[local * self.pixels + self.pixel[lo:hi]].float() * w[:, None]
        cells = (b - a) * self.size * self.size
        value = torch.zeros(cells, c, device=images.device).index_add(0, dest, vals)
        weight = torch.zeros(cells, device=images.device).index_add_(0, dest, w)
        return value.view(b - a, -1, c), weight.view(b - a, -1)


def cross_view_spread(images: torch.Tensor, texels: ViewTexels, chunker: Chunker | None = None) -> float:
    """Weighted per-texel standard deviation of the views' colours, averaged over texels that two or
    more views see (0 = the views agree everywhere). Accumulated over the chunks of views of
    ``chunker`` (all views at once without one):
    ``var = (sum_v value_v^2 / w_v - (sum_v value_v)^2 / W) / W`` per texel and channel."""
    n, c = images.shape[:2]
    device = texels.texel.device
    chunker = chunker or Chunker(n, n, device)
    cells = texels.size * texels.size
    sq = torch.zeros(cells, c, dtype=torch.float64, device=device)
    total_value = torch.zeros(cells, c, dtype=torch.float64, device=device)
    seen_count = torch.zeros(cells, dtype=torch.int32, device=device)
    with torch.no_grad():
        for s in chunker.slices():
            value, weight = texels.sums(images[s].to(device), s)
            value, weight = value.double(), weight.double()
            seen = weight > 1e-8
            sq += torch.where(seen[..., None], value * value / weight.clamp_min(1e-8)[..., None], 0.0).sum(0)
            total_value += value.sum(0)
            seen_count += seen.sum(0, dtype=torch.int32)
        total = texels.total.double().clamp_min(1e-8)[:, None]
        var = ((sq - total_value * total_value / total) / total).clamp_min(0.0)
        multi = seen_count >= 2
        if not bool(multi.any()):
            return 0.0
        return float(var.sum(1).sqrt()[multi].mean())


def inversion_pass(
    backend: DiffusionBackend,
    param: torch.Tensor,
    texels: ViewTexels,
    average: torch.Tensor,
    chunker: Chunker,
) -> tuple[torch.Tensor, torch.Tensor]:
    """One pass of Alg. 2's loss over the views, chunk by chunk: decode, back-project, l1 to the fixed
    ``average`` (S*S, 3), backward. Adds the gradient to ``param.grad`` (the sum over chunks equals
    the whole batch's); returns the loss sum and the decodes' summed texture values (S*S, 3)."""
    device = param.device
    shared = texels.shared[None, :, None]
    loss = torch.zeros((), device=device)
    value_sum = torch.zeros(texels.size * texels.size, 3, device=device)
    for s in chunker.slices():
        value, weight = texels.sums(backend.decode(param[s], views=s), s)
        # sum_t w_v |avg_v - average| without dividing by w_v: |value_v - w_v * average|, over the
        # texels other views see too (elsewhere it is 0, and its subgradient rounding noise)
        part = ((value - weight[..., None] * average[None]).abs() * shared).sum()
        part.backward()  # Adam is scale-free: the unnormalized sum keeps fp16 gradients in range
        loss += part.detach()
        value_sum += value.detach().sum(0)
    return loss, value_sum


def gan_inversion(
    backend: DiffusionBackend,
    latents: torch.Tensor,
    texels: ViewTexels,
    params: TextureParams,
    report: Progress,
    should_cancel: CancelCheck | None,
    *,
    initial: torch.Tensor | None = None,
    fresh_average: bool = False,
    memory: MemoryBudget | None = None,
) -> tuple[torch.Tensor, dict]:
    """Alg. 2: per iteration, the weighted average texture of all decoded views (held fixed), then each
    view's l1 difference to it back-propagated through its own decode and back-projection; Adam.

    The views are decoded and back-propagated in chunks of views, the gradient summed over chunks, so
    the result does not depend on the chunk size. With ``view_chunk`` "auto" the chunk is sized from
    ``memory`` and one view's decode-and-backward cost, measured on the first chunk; when that fits
    fewer than all views, decoder checkpointing is measured on the next view and kept if it fits more
    (without ``memory``, all views at once). An explicit ``view_chunk`` runs as given. The average
    comes from the previous iteration's decodes (the first from ``initial``, the views decoded before
    inversion), which saves a decode of every view per iteration; ``fresh_average`` decodes them again
    first, as Alg. 2 is written.
    Stops early when the loss improves by less than ``invert_tol`` (relative) over 5 iterations (checked
    every 5 iterations: the only host read of the loop). Latents and Adam run in float32 on the
    backend's device, the decoder in the model's dtype.
    """
    n, c = latents.shape[0], 3
    device = backend.device
    param = latents.detach().to(device, torch.float32).clone().requires_grad_(True)
    opt = torch.optim.Adam([param], lr=params.invert_lr)
    backend.set_checkpointing(False)

    def checkpoint(on: bool) -> bool:
        backend.set_checkpointing(on)
        return backend.checkpointing == on

    chunker = Chunker(n, params.view_chunk, device, budget=memory, stage="invert", fallback=checkpoint)
    total = texels.total.clamp_min(1e-8)[:, None]  # (S*S, 1)

    def average_of(images_of: Callable[[slice], torch.Tensor]) -> torch.Tensor:
        value = torch.zeros(texels.size * texels.size, c, device=device)
        for s in slices(n, chunker.chunk or 1):
            value += texels.sums(images_of(s), s)[0].sum(0)
        return value / total

    def fresh(s: slice) -> torch.Tensor:
        with torch.no_grad():
            return backend.decode(param[s], views=s)

    def one_pass() -> tuple[torch.Tensor, torch.Tensor]:
        opt.zero_grad(set_to_none=True)
        return inversion_pass(backend, param, texels, average, chunker)

    average = average_of(lambda s: initial[s].to(device)) if initial is not None else average_of(fresh)
    losses: list[torch.Tensor] = []
    history: list[float] = []
    steps = params.invert_steps
    good = param.detach().clone()  # the latents at the last check with finite losses
    nonfinite = False
    try:
        for it in range(steps):
            _check_cancel(should_cancel)
            report("invert", it, steps)
            if fresh_average and it > 0:
                average = average_of(fresh)
            loss, value_sum = chunker.run(one_pass)
            opt.step()
            losses.append(loss)
            average = value_sum / total  # the next iteration's average, from these decodes
            if len(losses) % 5 == 0 or it == steps - 1:
                history = (torch.stack(losses) / texels.weight_sum).tolist()
                if not all(math.isfinite(v) for v in history[-5:]):
                    # an fp16 overflow in the decoder's backward: keep the last good latents
                    nonfinite = True
                    with torch.no_grad():
                        param.copy_(good)
                    break
                good = param.detach().clone()
                if len(history) > 5 and history[-6] - history[-1] < params.invert_tol * history[-6]:
                    break
    finally:
        backend.set_checkpointing(False)
    history = (torch.stack(losses) / texels.weight_sum).tolist() if losses else []
    report("invert", steps, steps)
    info = {
        "steps_run": len(history),
        "loss_first": history[0] if history else None,
        "loss_last": history[-1] if history else None,
        "view_chunk": chunker.chunk,
        "checkpointing": chunker.fallback_on,
        "average": "fresh" if fresh_average else "previous_iteration",
        "stopped_nonfinite": nonfinite,
    }
    return param.detach(), info


def seam_figure(mesh: Mesh, texture: torch.Tensor) -> float:
    """Mean colour jump across UV seams: for mesh edges whose two faces map them to different UVs,
    the mean |difference| of the texture sampled along the edge on each side (0 with no seams).

    Edges are matched by position with one sort (O(F log F)); :func:`engine.reference.seam_figure_loop`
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


def write_outputs(
    glctx: GLContext, result: TextureResult, out_dir, *, mesh_name: str = "mesh", preview_res: int = 384
) -> dict:
    """Write the formats of ``params.outputs`` (model.glb, model.zip, texture.png, model.usdz), then
    preview.png, views.png, metrics.json and manifest.json (each written then renamed). Returns the
    manifest, whose ``artifacts`` lists what was written. For a glTF scene, model.glb is the input
    document with its materials' base colours replaced; the others hold the flattened atlas result."""
    import json
    from pathlib import Path

    from engine.export import (
        atomic_write,
        glb_bytes,
        obj_structure,
        obj_zip_bytes,
        png_bytes,
        scene_glb_bytes,
        texture_image,
        variants_glb_bytes,
    )
    from engine.rebake import _jsonable, preview_cameras
    from engine.render import grid, render_textured

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    formats = result.params.outputs
    written = []
    looks = result.variants
    if "glb" in formats:
        if result.mesh.scene is not None and result.scene_uv is not None:  # an edit of the input document
            glb = scene_glb_bytes(
                result.mesh.scene,
                result.material_textures,
                plan=result.scene_uv,
                atlas=result.atlas_texture,
                variants=[(v.name, {**v.material_textures, "atlas": v.atlas_texture}) for v in looks] or None,
            )
        elif looks:
            glb = variants_glb_bytes(result.mesh, [(v.name, v.texture) for v in looks])
        else:
            glb = glb_bytes(result.mesh, result.texture)
        atomic_write(out / "model.glb", glb)
    if "zip" in formats:
        structure = obj_structure(result)
        per_look = None
        if looks:
            own = "textures" in structure  # an OBJ's slots with their own textures
            per_look = [(v.name, v.texture, v.material_textures if own else None) for v in looks]
        atomic_write(
            out / "model.zip", obj_zip_bytes(result.mesh, result.texture, **structure, variants=per_look)
        )
    written += [OUTPUT_ARTIFACTS[f] for f in OUTPUT_FORMATS if f in formats and f != "usdz"]
    if "png" in formats:
        atomic_write(out / "texture.png", png_bytes(texture_image(result.texture)))
        for v in looks:  # each look's own texture, named by the look
            atomic_write(out / variant_texture_name(v.name), png_bytes(texture_image(v.texture)))
            written.append(variant_texture_name(v.name))
    if "usdz" in formats:
        from engine.usdz import usdz_bytes

        atomic_write(out / "model.usdz", usdz_bytes(result))
        written.append(OUTPUT_ARTIFACTS["usdz"])
    # the job's views, then its fill views (framed in orange), then four previews
    nv, nf = len(result.cameras), len(result.fill_cameras)
    cams = list(result.cameras) + list(result.fill_cameras) + preview_cameras(4)
    renders = render_textured(glctx, result.mesh, cams, preview_res, texture=result.texture)
    renders[nv : nv + nf] = mark_fill(renders[nv : nv + nf])
    atomic_write(out / "preview.png", png_bytes(grid(renders, columns=max(4, nv + nf))))
    shown = result.views
    if result.fill_views is not None and nf:
        shown = torch.cat([result.views, mark_fill(result.fill_views.to(result.views.dtype))])
    atomic_write(out / "views.png", png_bytes(grid(shown, columns=min(8, len(shown)))))
    timings = {**result.timings, "export": time.perf_counter() - t0}
    metrics = {**result.metrics, "seconds": timings}
    atomic_write(out / "metrics.json", (json.dumps(_jsonable(metrics), indent=2) + "\n").encode())
    device = torch.device(result.backend.get("device", "cpu"))
    man = manifest(result, mesh_name, glctx, peak_memory(device, result.metrics.get("memory")))
    man["seconds"] = timings
    man["artifacts"] = written + ["preview.png", "views.png", "metrics.json", "manifest.json"]
    atomic_write(out / "manifest.json", (json.dumps(_jsonable(man), indent=2, default=str) + "\n").encode())
    return man
