"""The paper's pipeline (Alg. 3 with Alg. 2 inside): multi-view MultiDiffusion on a spherical-harmonic
latent texture, GAN inversion in latent space, and the bake. One entry point, :func:`texture_mesh`.

It reads top to bottom: check inputs, then the numbered stages, the denoising loop written out.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import replace

import numpy as np
import torch
import torch.nn.functional as F

from engine.backends.base import DiffusionBackend, depth_condition
from engine.chunks import Chunker, MemoryBudget
from engine.costs import fill_cap
from engine.errors import ParamError
from engine.geometry.cameras import Camera, make_cameras
from engine.geometry.project import view_weights
from engine.geometry.raster import GBuffers, rasterize, rasterize_uv
from engine.geometry.render import material_colors
from engine.io.channels import BASE_COLOR
from engine.io.result import ATLAS, Look, TextureResult
from engine.meshdata import Mesh
from engine.params import JOB_STAGES, LookSpec, TextureParams
from engine.pipeline.bake import bake_look
from engine.pipeline.context import JobContext
from engine.pipeline.diffusion import multiview_diffusion
from engine.pipeline.fill import FillGroup, Lap, Painted, fill_look, fill_looks, fill_weights, group_views
from engine.pipeline.fill_plan import soft_mask
from engine.pipeline.inversion import decode_fill, invert_look
from engine.pipeline.prepare import Prepared, PreparedMismatch, prep_key, prepare
from engine.pipeline.references import (
    AlignedReference,
    ReferenceImage,
    merge_known,
    overlay_references,
    overlay_scene_references,
    place_references,
    reference_cameras,
    reference_known,
    with_references,
)
from engine.pipeline.selection import MaterialSelection
from engine.pipeline.types import (
    FillOutcome,
    Inverted,
    JobGeometry,
    KnownPixels,
    LatentViews,
    LookOutcome,
    surfaces,
)
from engine.pipeline.views import ViewTexels

STAGES = JOB_STAGES[1:-1]  # the stages texture_mesh reports; the job adds load and export


MIN_AUTO_LATENT = 128  # the paper's smallest latent texture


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


def texture_mesh(
    mesh: Mesh,
    ctx: JobContext,
    *,
    prepared: Prepared | None = None,
    references: Sequence[ReferenceImage] = (),
) -> TextureResult:
    """Texture a loaded mesh from a prompt (Alg. 3) in the job ``ctx`` (its backend, GL context,
    parameters, memory budget, progress and cancel check). Raises :class:`ParamError` for bad
    parameters, :class:`engine.errors.EngineError` subclasses for unusable input, :class:`CanceledError`
    when the cancel check turns true (checked at every diffusion and inversion step).

    ``ctx.memory`` is the job's memory budget on the backend's device (None: the device's "auto"
    budget): with ``view_chunk`` "auto" every batched op over views is chunked to stay within it.
    ``prepared``: stage 1 as :func:`engine.pipeline.prepare.prepare` made it for this mesh and these
    parameters (maybe on another host); without it, stage 1 runs here. ``references``: the images of
    ``params.references``, read (:func:`engine.pipeline.references.read_references`)."""
    params, backend = ctx.params, ctx.backend
    check_inputs(params, backend)
    timings: dict[str, float] = {}
    if ctx.memory is None:
        ctx = replace(ctx, memory=MemoryBudget.for_device(backend.device))
    ctx.memory.start()  # the manifest's peak is this job's, not the resident worker's

    # 1. UVs: the materials check and both layouts (done by the preparation step when it ran apart)
    if prepared is None:
        prepared = prepare(
            mesh, params, glctx=ctx.glctx, progress=ctx.progress, should_cancel=ctx.should_cancel
        )
    elif prepared.key != prep_key(params):
        raise PreparedMismatch("prepared was made for other UV or material parameters")
    selection = prepared.selection or MaterialSelection.of(mesh, prepared.chosen)
    timings["uv"] = prepared.seconds  # where it ran, here or on a preparation host

    # 2. cameras
    with timed(timings, "cameras"):
        ctx.progress("cameras", 0, 1)
        cameras = make_cameras(
            params.views, params.camera_layout, angles=params.angles, front_weight=params.front_weight
        )
        n_main = len(cameras)
        cameras = cameras + reference_cameras(list(references))  # each reference's exact view

    # 3. rasterize at image and latent resolution; weights; a materials selection's known pixels
    with timed(timings, "rasterize"):
        ctx.progress("rasterize", 0, 1)
        geometry, latent_views = rasterize_job(ctx, mesh, prepared, selection, cameras)
        known = kept_pixels(ctx, mesh, selection, cameras) if selection.kept is not None else None
        # the references aligned in their views, and held as known pixels of their looks
        looks = params.look_specs()
        aligned = place_references(geometry, list(references), n_main, params.reference_min_iou)
        if aligned:
            latent = latent_views.buf.resolution
            known = merge_known(known, reference_known(backend, aligned, looks, len(cameras), latent))

    # 4. diffuse: MultiDiffusion on the SH latent texture, every look together
    with timed(timings, "diffuse"):
        latents_all = multiview_diffusion(
            ctx, latent_views, looks=looks, variant_alpha=params.variant_alpha, known=known
        )
    del known, latent_views

    # 5 to 7, look by look: invert, fill, bake
    done = invert_fill_bake(ctx, geometry, looks, latents_all, timings, aligned)
    del latents_all
    if fill_cap(params) == 0:
        del timings["fill"]
    result = assemble_result(ctx, geometry, looks, done, timings)
    result.metrics["references"] = [
        {"view": r.spec.view, "look": r.spec.look, "image": r.spec.image, **r.alignment.as_dict()}
        for r in aligned
    ]
    if aligned:  # the art as it lies in each view, for the outputs' references.png
        art = torch.stack([torch.where(r.mask > 0, r.rgb, torch.ones_like(r.rgb)) for r in aligned])
        result = replace(result, reference_art=art)
    return result


def invert_fill_bake(
    ctx: JobContext,
    geometry: JobGeometry,
    looks: list[LookSpec],
    latents_all: torch.Tensor,
    timings: dict[str, float],
    aligned: list[AlignedReference] = (),
) -> list[LookOutcome]:
    """Stages 5 to 7 for every look of ``latents_all`` (L x N, C, h, w): each look's views stay on the
    device from its inversion to its bake; coupled looks (Alg. 1) paint their fill together, as their
    main pass ran, so all of them are inverted first."""
    n, nl = len(geometry.cameras), len(looks)
    coupled = ctx.params.variant_alpha > 0 and nl > 1 and fill_cap(ctx.params) > 0
    fill_cache: dict = {}  # the fill's visibility and plan are geometry: made for the first look only
    owns = [  # each look's own prompt and seed, and its share of every stage's progress
        ctx.with_params(prompt=k.prompt, negative_prompt=k.negative_prompt, seed=k.seed).of_look(j, nl)
        for j, k in enumerate(looks)
    ]

    def invert(j: int) -> Inverted:
        # 5. invert (Alg. 2): make the look's decoded views agree in texture space
        with timed(timings, "invert"):
            return invert_look(owns[j], geometry, latents_all[j * n : (j + 1) * n])

    def fill_and_bake(j: int, inverted: Inverted, fill: FillOutcome | None) -> LookOutcome:
        # 6. fill: extra views paint what the job's views missed but some exterior camera sees
        if fill is None:
            with timed(timings, "fill"):
                fill = fill_look(owns[j], geometry, inverted.views, fill_cache, paint_group)
        # 7. bake: its decoded views (and fill views) into its textures, on the backend's device; its
        # references' own pixels ahead of the generated views
        geo, name = geometry, looks[j].name
        if any(ref.applies_to(name) for ref in aligned):
            views, weights = with_references(inverted.views, geometry.img_w, aligned, name)
            inverted, geo = replace(inverted, views=views), replace(geometry, img_w=weights)
        with timed(timings, "bake"):
            baked = bake_look(owns[j].checked(), geo, inverted, fill)
            if geo is geometry:
                return baked
            texture, share = overlay_references(baked.texture, aligned, geometry, name)
            figures = {"texels_from_references": round(float(share.mean()), 4)}
            materials = {k: v[BASE_COLOR] for k, v in baked.textures.items() if isinstance(k, int)}
            atlas = baked.textures.get(ATLAS, {}).get(BASE_COLOR)
            if geometry.scene_uv is not None:  # a scene's (or multi-material OBJ's) textures, own UVs
                materials, atlas = overlay_scene_references(
                    ctx.glctx, materials, atlas, aligned, geometry, name
                )
            return replace(
                baked, textures=surfaces(texture, materials, atlas), metrics={**baked.metrics, **figures}
            )

    if not coupled:
        return [fill_and_bake(j, invert(j), None) for j in range(nl)]
    inverted_all = [invert(j) for j in range(nl)]
    with timed(timings, "fill"):
        fills = fill_looks(ctx, geometry, [v.views for v in inverted_all], looks, paint_group)
    return [fill_and_bake(j, inverted_all[j], fills[j]) for j in range(nl)]


def paint_group(ctx: JobContext, geo: JobGeometry, group: FillGroup, lap: Lap) -> Painted:
    """Stage 6d to 6f for one group of fill views (:func:`engine.pipeline.fill.fill_unseen` hands
    each in): a MultiDiffusion over the group with the known pixels of each look's main-pass texture
    blended in (with several looks, every look's views together, coupled by their ``variant_alpha``),
    the views' bake weights (0 where the main pass's texture is kept), and with the group's anchors
    (each look's main views, held fixed) Alg. 2 over each look's fill latents before the decode."""
    fb, known, views = group_views(ctx, geo, group, lap)
    latents = multiview_diffusion(
        ctx, views, known=known, seed=group.seed(ctx.params), stage="fill", looks=group.specs(),
        variant_alpha=group.variant_alpha,
    )  # fmt: skip
    latent_size = views.texture_size
    del known, views
    lap("diffuse")
    w = fill_weights(ctx, geo, fb, group.known)
    anchors = group.anchors
    texels = ViewTexels(fb.uv, w, ctx.params.invert_texture_size, ctx.device) if anchors else None
    decoded, inversions = decode_fill(ctx, latents, len(group.cams), texels, anchors)
    lap("invert" if texels is not None else "decode")
    return Painted(decoded, fb.uv, w, latent_size, inversions)


@contextmanager
def timed(timings: dict[str, float], stage: str) -> Iterator[None]:
    """Add the seconds of the ``with`` block to ``timings[stage]`` (a stage may run once per look)."""
    t0 = time.perf_counter()
    try:
        yield
    finally:
        timings[stage] = timings.get(stage, 0.0) + time.perf_counter() - t0


def check_inputs(params: TextureParams, backend: DiffusionBackend) -> None:
    """The parameters' own checks, and the resolution against the backend (:class:`ParamError`)."""
    params.check()
    if params.resolution % backend.resolution_multiple:
        raise ParamError(
            f"resolution must be a multiple of {backend.resolution_multiple} for {backend.name}, "
            f"got {params.resolution}"
        )


def rasterize_job(
    ctx: JobContext, mesh: Mesh, prepared: Prepared, selection: MaterialSelection, cameras: list[Camera]
) -> tuple[JobGeometry, LatentViews]:
    """Stage 3: the views' G-buffers at image resolution (with their bake weights and the chart mask:
    :class:`JobGeometry`), and at latent resolution with their weights (N, h, w) and the depth
    condition (N, 1, h, w) on the backend's device, for the diffusion (:class:`LatentViews`)."""
    backend, glctx, params, device = ctx.backend, ctx.glctx, ctx.params, ctx.device
    target, uv_report = prepared.target(mesh), prepared.uv_report
    latent_res = params.resolution // backend.vae_scale_factor
    verts, valid = target.normalized_vertices(), target.valid_faces()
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
    geometry = JobGeometry(
        mesh, target, cameras, img_buf, img_w, charts, latent_size, selection, uv_report, prepared.scene_uv
    )
    return geometry, LatentViews(cameras, lat_buf, lat_w, depth, latent_size)


def assemble_result(
    ctx: JobContext,
    geometry: JobGeometry,
    looks: list[LookSpec],
    done: list[LookOutcome],
    timings: dict[str, float],
) -> TextureResult:
    """The :class:`TextureResult` of the looks' outcomes, the job's memory report in the metrics
    (and every look's figures, for a job with variants)."""
    params, first = ctx.params, done[0]
    metrics = {**first.metrics, "memory": ctx.memory.report()}  # the job's peak, every look's work in it
    if params.variants:
        metrics = {
            **metrics,
            "variant_alpha": params.variant_alpha,
            "variants": [
                {"name": look.name, "prompt": look.prompt, "seed": look.seed, **look_figures(d.metrics)}
                for look, d in zip(looks, done, strict=True)
            ],
        }
    return TextureResult(
        geometry.target,
        [
            Look(look.name, look.prompt, look.seed, d.textures, d.views, d.fill_views)
            for look, d in zip(looks, done, strict=True)
        ],
        named_looks=bool(params.variants),
        source=geometry.source,
        scene_uv=geometry.scene_uv,
        chosen_materials=geometry.selection.chosen,
        cameras=geometry.cameras,
        fill_cameras=first.fill_cameras,
        metrics=metrics,
        timings=timings,
        uv_report=geometry.uv_report,
        latent_texture_size=geometry.latent_size,
        params=params,
        backend=ctx.backend.describe(),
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


def look_figures(metrics: dict) -> dict:
    """A look's own entry in metrics.json's ``variants``: its quality figures and material report."""
    out = {k: metrics.get(k) for k in LOOK_FIGURES}
    out["inversion"] = metrics.get("inversion")
    out["materials"] = metrics.get("materials")
    out["fill_views"] = len((metrics.get("fill") or {}).get("views") or [])
    return out


def kept_pixels(
    ctx: JobContext, mesh: Mesh, selection: MaterialSelection, cameras: list[Camera]
) -> KnownPixels:
    """The main views' known pixels for a ``materials`` selection: its kept faces with
    their own materials (the input's textures and factors, in its own UVs), encoded, with a mask
    softened by a Gaussian of one latent pixel; every look takes them to each step with its own views'
    starting noise (:class:`KnownPixels`)."""
    backend, glctx, params, device = ctx.backend, ctx.glctx, ctx.params, ctx.device
    res, scale = params.resolution, backend.vae_scale_factor
    n = len(cameras)
    buf = rasterize(
        glctx, mesh.normalized_vertices(), mesh.faces, cameras, res, uv=mesh.uv, face_mask=mesh.valid_faces()
    )
    colors = material_colors(mesh, buf)
    kept_t = torch.from_numpy(selection.kept)
    hard_all = buf.mask & kept_t[buf.face_id.clamp_min(0)]
    soft = torch.zeros(n, 1, res, res)

    def encode(s: slice) -> torch.Tensor:
        on, hard = buf.mask[s].to(device), hard_all[s].to(device)
        soft[s] = soft_mask(hard, radius=float(max(1, scale)), within=on).cpu()
        images = torch.where(hard[:, None], colors[s].to(device), 0.5)
        return backend.encode(images).float()

    encoder = Chunker(n, params.view_chunk, device, budget=ctx.memory, stage="known_encode")
    with torch.no_grad():
        latents = encoder.map(encode)
    lat_mask = F.avg_pool2d(soft, scale) if scale > 1 else soft
    return KnownPixels(latents, lat_mask.to(device))  # each look's noise: its views' own
