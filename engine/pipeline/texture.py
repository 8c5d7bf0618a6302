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

from engine.backends.base import DiffusionBackend, depth_condition
from engine.chunks import MemoryBudget
from engine.costs import fill_cap
from engine.errors import ParamError
from engine.geometry.cameras import Camera, make_cameras
from engine.geometry.project import view_weights
from engine.geometry.raster import GBuffers, GLContext, rasterize, rasterize_uv
from engine.geometry.scene_uv import SceneUV
from engine.geometry.uv import UVReport
from engine.io.channels import BASE_COLOR
from engine.io.result import ATLAS, Look, TextureResult
from engine.meshdata import Mesh
from engine.params import JOB_STAGES, LookSpec, TextureParams
from engine.pipeline.bake import LookOutcome, bake_look, surfaces
from engine.pipeline.diffusion import CancelCheck, Progress, cancel_checked, multiview_diffusion
from engine.pipeline.fill import FillOutcome, fill_look, fill_looks
from engine.pipeline.inversion import Inverted, invert_look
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
from engine.pipeline.result import JobGeometry, look_figures
from engine.pipeline.selection import MaterialSelection, kept_pixels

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
    params: TextureParams,
    *,
    backend: DiffusionBackend,
    glctx: GLContext,
    progress: Progress | None = None,
    should_cancel: CancelCheck | None = None,
    memory: MemoryBudget | None = None,
    prepared: Prepared | None = None,
    references: Sequence[ReferenceImage] = (),
) -> TextureResult:
    """Texture a loaded mesh from a prompt (Alg. 3). Raises :class:`ParamError` for bad parameters,
    :class:`engine.errors.EngineError` subclasses for unusable input, :class:`CanceledError` when
    ``should_cancel`` turns true (checked at every diffusion and inversion step).

    ``memory`` is the job's memory budget on the backend's device (default: the device's "auto"
    budget): with ``view_chunk`` "auto" every batched op over views is chunked to stay within it.
    ``prepared``: stage 1 as :func:`engine.pipeline.prepare.prepare` made it for this mesh and these
    parameters (maybe on another host); without it, stage 1 runs here. ``references``: the images of
    ``params.references``, read (:func:`engine.pipeline.references.read_references`)."""
    check_inputs(params, backend)
    report = progress or (lambda stage, step, total: None)
    timings: dict[str, float] = {}
    memory = memory or MemoryBudget.for_device(backend.device)
    memory.start()  # the manifest's peak is this job's, not the resident worker's

    # 1. UVs: the materials check and both layouts (done by the preparation step when it ran apart)
    if prepared is None:
        prepared = prepare(mesh, params, glctx=glctx, progress=report, should_cancel=should_cancel)
    elif prepared.key != prep_key(params):
        raise PreparedMismatch("prepared was made for other UV or material parameters")
    target, uv_report, scene_uv = prepared.target(mesh), prepared.uv_report, prepared.scene_uv
    selection = prepared.selection or MaterialSelection.of(mesh, prepared.chosen)
    timings["uv"] = prepared.seconds  # where it ran, here or on a preparation host

    # 2. cameras
    with timed(timings, "cameras"):
        report("cameras", 0, 1)
        cameras = make_cameras(
            params.views, params.camera_layout, angles=params.angles, front_weight=params.front_weight
        )
        n_main = len(cameras)
        cameras = cameras + reference_cameras(list(references))  # each reference's exact view

    # 3. rasterize at image and latent resolution; weights; a materials selection's known pixels
    with timed(timings, "rasterize"):
        report("rasterize", 0, 1)
        geometry, lat_buf, lat_w, depth = rasterize_job(
            glctx, target, cameras, params, backend, uv_report, selection
        )
        known = None
        if selection.kept is not None:
            known = kept_pixels(backend, glctx, mesh, selection, cameras, params, memory, lat_buf.resolution)
        # the references aligned in their views, and held as known pixels of their looks
        looks = params.look_specs()
        aligned = place_references(geometry, list(references), n_main, params.reference_min_iou)
        if aligned:
            known = merge_known(
                known, reference_known(backend, aligned, looks, len(cameras), lat_buf.resolution)
            )

    # 4. diffuse: MultiDiffusion on the SH latent texture, every look together
    with timed(timings, "diffuse"):
        latents_all = multiview_diffusion(
            backend, glctx, params, cameras, lat_buf, lat_w, depth, geometry.latent_size, report,
            should_cancel, memory, looks=looks, variant_alpha=params.variant_alpha, known=known,
        )  # fmt: skip
    del known, lat_buf, lat_w, depth

    # 5 to 7, look by look: invert, fill, bake
    done = invert_fill_bake(
        backend, glctx, params, mesh, scene_uv, uv_report, geometry, looks, latents_all, report,
        should_cancel, memory, timings, aligned,
    )  # fmt: skip
    del latents_all
    if fill_cap(params) == 0:
        del timings["fill"]
    result = assemble_result(
        params, backend, mesh, geometry, uv_report, scene_uv, looks, done, timings, memory
    )
    result.metrics["references"] = [
        {"view": r.spec.view, "look": r.spec.look, "image": r.spec.image, **r.alignment.as_dict()}
        for r in aligned
    ]
    if aligned:  # the art as it lies in each view, for the outputs' references.png
        art = torch.stack([torch.where(r.mask > 0, r.rgb, torch.ones_like(r.rgb)) for r in aligned])
        result = replace(result, reference_art=art)
    return result


def invert_fill_bake(
    backend: DiffusionBackend,
    glctx: GLContext,
    params: TextureParams,
    mesh: Mesh,
    scene_uv: SceneUV | None,
    uv_report: UVReport,
    geometry: JobGeometry,
    looks: list[LookSpec],
    latents_all: torch.Tensor,
    report: Progress,
    should_cancel: CancelCheck | None,
    memory: MemoryBudget,
    timings: dict[str, float],
    aligned: list[AlignedReference] = (),
) -> list[LookOutcome]:
    """Stages 5 to 7 for every look of ``latents_all`` (L x N, C, h, w): each look's views stay on the
    device from its inversion to its bake; coupled looks (Alg. 1) paint their fill together, as their
    main pass ran, so all of them are inverted first."""
    n, nl = len(geometry.cameras), len(looks)
    coupled = params.variant_alpha > 0 and nl > 1 and fill_cap(params) > 0
    fill_cache: dict = {}  # the fill's visibility and plan are geometry: made for the first look only
    owns = [
        params.model_copy(update={"prompt": k.prompt, "negative_prompt": k.negative_prompt, "seed": k.seed})
        for k in looks
    ]

    def invert(j: int) -> Inverted:
        # 5. invert (Alg. 2): make the look's decoded views agree in texture space
        with timed(timings, "invert"):
            latents = latents_all[j * n : (j + 1) * n]
            return invert_look(
                backend, owns[j], geometry, latents, of_look(report, j, nl), should_cancel, memory
            )

    def fill_and_bake(j: int, inverted: Inverted, fill: FillOutcome | None) -> LookOutcome:
        look_report = of_look(report, j, nl)
        # 6. fill: extra views paint what the job's views missed but some exterior camera sees
        if fill is None:
            with timed(timings, "fill"):
                fill = fill_look(
                    backend, glctx, owns[j], geometry, inverted.views, look_report, should_cancel, memory,
                    fill_cache,
                )  # fmt: skip
        # 7. bake: its decoded views (and fill views) into its textures, on the backend's device; its
        # references' own pixels ahead of the generated views
        geo = geometry
        if any(ref.applies_to(looks[j].name) for ref in aligned):
            views, weights = with_references(inverted.views, geometry.img_w, aligned, looks[j].name)
            inverted, geo = replace(inverted, views=views), replace(geometry, img_w=weights)
        with timed(timings, "bake"):
            baked = bake_look(
                backend, glctx, owns[j], mesh, scene_uv, uv_report, geo, inverted, fill,
                cancel_checked(look_report, should_cancel), memory,
            )  # fmt: skip
            if geo is geometry:
                return baked
            texture, share = overlay_references(baked.texture, aligned, geometry, looks[j].name)
            figures = {"texels_from_references": round(float(share.mean()), 4)}
            materials = {k: v[BASE_COLOR] for k, v in baked.textures.items() if isinstance(k, int)}
            atlas = baked.textures.get(ATLAS, {}).get(BASE_COLOR)
            if scene_uv is not None:  # a scene's (or a multi-material OBJ's) textures in their own UVs
                materials, atlas = overlay_scene_references(
                    glctx, mesh, scene_uv, materials, atlas, aligned, geometry, looks[j].name
                )
            return replace(
                baked, textures=surfaces(texture, materials, atlas), metrics={**baked.metrics, **figures}
            )

    if not coupled:
        return [fill_and_bake(j, invert(j), None) for j in range(nl)]
    inverted_all = [invert(j) for j in range(nl)]
    with timed(timings, "fill"):
        views = [v.views for v in inverted_all]
        fills = fill_looks(backend, glctx, params, geometry, views, looks, report, should_cancel, memory)
    return [fill_and_bake(j, inverted_all[j], fills[j]) for j in range(nl)]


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


def of_look(report: Progress, j: int, looks: int) -> Progress:
    """The progress of look ``j`` of ``looks`` as one stage's progress over every look."""
    return lambda stage, i, total: report(stage, j * total + i, looks * total)


def rasterize_job(
    glctx: GLContext,
    target: Mesh,
    cameras: list[Camera],
    params: TextureParams,
    backend: DiffusionBackend,
    uv_report: UVReport,
    selection: MaterialSelection,
) -> tuple[JobGeometry, GBuffers, torch.Tensor, torch.Tensor]:
    """Stage 3: the views' G-buffers at image resolution (with their bake weights and the chart mask:
    :class:`JobGeometry`), and at latent resolution with their weights (N, h, w) and the depth
    condition (N, 1, h, w) on the backend's device, for the diffusion."""
    device = backend.device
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
    geometry = JobGeometry(target, cameras, img_buf, img_w, charts, latent_size, selection)
    return geometry, lat_buf, lat_w, depth


def assemble_result(
    params: TextureParams,
    backend: DiffusionBackend,
    mesh: Mesh,
    geometry: JobGeometry,
    uv_report: UVReport,
    scene_uv: SceneUV | None,
    looks: list[LookSpec],
    done: list[LookOutcome],
    timings: dict[str, float],
    memory: MemoryBudget,
) -> TextureResult:
    """The :class:`TextureResult` of the looks' outcomes, the job's memory report in the metrics
    (and every look's figures, for a job with variants)."""
    first = done[0]
    metrics = {**first.metrics, "memory": memory.report()}  # the job's peak, every look's work in it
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
        source=mesh,
        scene_uv=scene_uv,
        chosen_materials=geometry.selection.chosen,
        cameras=geometry.cameras,
        fill_cameras=first.fill_cameras,
        metrics=metrics,
        timings=timings,
        uv_report=uv_report,
        latent_texture_size=geometry.latent_size,
        params=params,
        backend=backend.describe(),
    )
