"""The cost model of a job, from its parameters alone (no torch: the API, the CLI and the worker
share it): each stage's units of work for the progress fraction and ETA, the seconds a unit takes
until a worker has measured its model, the bake's memory, and advice when a texture is finer than
the job's views can resolve."""

from __future__ import annotations

import math
from dataclasses import dataclass

from engine.params import BOUNDS, JOB_STAGES, REFERENCE_WORK_SIDE, TextureParams

# seconds per unit of :func:`stage_work` until a worker has measured its model (tiny on 2 CPU cores);
# each finished stage updates its model's rates in Redis, shared by every worker
DEFAULT_STAGE_RATES = dict(zip(JOB_STAGES, (0.5, 1.0, 0.0, 2.0, 0.5, 2.5, 0.5, 0.6, 0.25), strict=True))

# bytes the bake's assembly takes per sample point (its moments row and the per-point temporaries),
# its system per touched texel (9 values and int32 columns, C = 3 right-hand side and 5 CG vectors,
# ids), and a band of the texture-sized passes per texel and channel (engine.geometry.bake)
BAKE_POINT_BYTES = 4 * (9 + 4 + 4 * 3) + 64
BAKE_TEXEL_BYTES = 9 * (4 + 4) + 6 * 3 * 4 + 40
BAKE_ROW_BYTES = 40

SURFACE_SHARE = 0.35  # of a view's pixels that show the mesh, typically (measured: 0.2 to 0.4)
UV_SHARE = 0.6  # of a texture's texels inside its UV charts, typically
TEXELS_PER_PIXEL_WARN = 4.0  # a texture this much finer (in area) than the views: most texels unseen

LATENT_CHANNELS = 4  # SD2's latent channels
LATENT_DOWNSCALE = 8  # view pixels per latent pixel, a side
# dense (K, C, L, L) arrays of the SH latent texture alive at once within a denoising step, a look:
# the fuse's solve, its float32 result and the texture-space noise (the measurement of 1.6 GB
# a look at L = 2048, order 2 is 2.7 of them)
LATENT_COPIES = 3
AUTO_LATENT_ESTIMATE = 196  # the paper's larger size, what "auto" gives on a typical atlas at most


def fill_cap(p: TextureParams) -> int:
    """The most fill views a job may add: ``fill_views``, or "auto": as many as the job's views (the
    UNet work of at most one diffusion pass; the picking stops earlier at ``fill_target``)."""
    if p.fill_views == "auto":
        views = len(p.angles) if p.camera_layout == "list" and p.angles else int(p.views)
        return min(views, int(BOUNDS["fill_views"][1]))
    return int(p.fill_views or 0)


def fill_work(p: TextureParams, looks: int = 1) -> float:
    """The fill stage's units: the visibility rasterization of the candidates (once: geometry), then,
    for each of ``looks``, at most :func:`fill_cap` views through every step and two decodes (0 when
    the fill is off)."""
    cap = fill_cap(p)
    if cap == 0:
        return 0.0
    mp = p.resolution * p.resolution / 1e6
    return 0.1 * (p.fill_candidates + p.views) * mp + looks * cap * (p.steps + 2) * mp


def stage_work(p: TextureParams) -> dict[str, float]:
    """Units of work of each stage of a texturing job, in pipeline order, for a whole-job progress
    fraction and ETA: megapixels each stage pushes through its model or kernels (a worker learns each
    stage's seconds per unit for its model)."""
    mp = p.resolution * p.resolution / 1e6
    texture = (p.texture_size / 1024) ** 2
    looks = len(p.look_specs())  # the geometry stages run once, the model's stages once per look
    inversion = (p.invert_steps if p.invert else 0) * p.views * mp
    work = {
        "load": 1.0,
        "uv": 1.0,
        "cameras": 0.0,
        # with materials, the kept parts' views are encoded here too
        "rasterize": p.views * mp * (2 if p.materials is not None else 1),
        "diffuse": looks * p.steps * p.views * mp,
        "invert": looks * (inversion + 2 * p.views * mp),  # the decodes before and after
        "fill": fill_work(p, looks),
        "bake": looks * (p.views * mp + texture),
        "export": 1.0 + looks * texture,
    }
    assert tuple(work) == JOB_STAGES
    return work


def bake_bytes(views: int, pixels: int, size: int, channels: int = 3) -> int:
    """One bake's memory, typically, with everything at once: the pixels that show the mesh as points
    touching 4 texels each (at most the charts'), the texture with its masks, and one full band."""
    points = int(views * pixels * SURFACE_SHARE)
    touched = min(int(size * size * UV_SHARE), 4 * points)
    return (
        points * BAKE_POINT_BYTES
        + touched * BAKE_TEXEL_BYTES
        + size * size * (4 * channels + 2 + BAKE_ROW_BYTES * channels)
    )


@dataclass(frozen=True)
class MemoryEstimate:
    """The bytes of a job that no chunking can shrink, by stage: ``diffuse``, every look's SH latent
    texture (the looks run in one loop); ``bake``, the solve over the texels the pixels touch, one
    texture with its masks and the finished textures kept until the export (each look's float32
    texture, each material's uint8 one); in both, the references' images. The budget must also hold what is
    resident (the model)."""

    diffuse: int
    bake: int

    @property
    def peak(self) -> int:
        return max(self.diffuse, self.bake)

    def stage(self) -> str:
        return "diffuse" if self.diffuse >= self.bake else "bake"


def memory_floor(p: TextureParams, materials: int = 1) -> MemoryEstimate:
    """What a job takes at the least, whatever its budget chunks (:class:`MemoryEstimate`), from its
    parameters and its mesh's material count (textures per look)."""
    looks = len(p.look_specs())
    k = (p.sh_order + 1) ** 2
    side = AUTO_LATENT_ESTIMATE if p.latent_texture_size in (None, "auto") else int(p.latent_texture_size)
    refs = len(p.references or ())
    # the references as read (RGBA) and as aligned in their views (RGB and a mask, float32)
    held = refs * (REFERENCE_WORK_SIDE**2 * 4 + p.resolution**2 * 16)
    diffuse = looks * LATENT_COPIES * k * LATENT_CHANNELS * side * side * 4 + held
    views = int(p.views) + fill_cap(p) + refs  # each reference adds its exact view
    points = int(views * p.resolution * p.resolution * SURFACE_SHARE)
    size = p.texture_size
    touched = min(int(size * size * UV_SHARE), 4 * points)
    one = size * size * (4 * 3 + 2)  # a texture in fit with its masks
    kept = looks * size * size * 3 * (4 + max(0, materials))  # float32 look textures, uint8 materials
    return MemoryEstimate(diffuse=diffuse, bake=touched * BAKE_TEXEL_BYTES + one + kept + held)


def textured_materials(p: TextureParams, materials: int) -> int:
    """How many of a mesh's ``materials`` get a texture of their own: a ``materials`` selection's."""
    return max(1, min(len(p.materials), materials) if p.materials is not None else materials)


def check_memory_fits(p: TextureParams, materials: int, room: int) -> None:
    """Raise :class:`engine.errors.OverMemoryBudget` when the job's :func:`memory_floor` cannot fit
    ``room`` bytes (its budget less what is resident)."""
    from engine.errors import OverMemoryBudget

    count = textured_materials(p, materials)
    estimate = memory_floor(p, count)
    if estimate.peak > room:
        raise OverMemoryBudget(over_budget_message(estimate, room, p, count))


def over_budget_message(estimate: MemoryEstimate, room: int, p: TextureParams, materials: int = 1) -> str:
    """Why a job cannot fit ``room`` bytes, and what to lower."""
    gib = 2**30
    if estimate.stage() == "diffuse":
        lower = "latent_texture_size, sh_order or the number of variants"
    else:
        each = f" (the mesh has {materials} materials, a texture each)" if materials > 1 else ""
        lower = "texture_size" + each
    return (
        f"this job needs at least {estimate.peak / gib:.1f} GiB in its {estimate.stage()} stage, more "
        f"than the {room / gib:.1f} GiB the memory budget leaves (MESHTEX_MEMORY_BUDGET or "
        f"--memory-budget, less what is resident: the model); lower {lower}"
    )


def texels_per_pixel(p: TextureParams) -> float:
    """Texels inside the charts per view pixel that shows the mesh, typically (1 or less: the views
    resolve the texture; well above: most texels are filled between the pixels, not seen)."""
    pixels = int(p.views) * p.resolution * p.resolution * SURFACE_SHARE
    return p.texture_size**2 * UV_SHARE / max(1.0, pixels)


def texture_size_advice(p: TextureParams, rates: dict[str, float] | None = None) -> dict | None:
    """A warning when ``texture_size`` is far finer than the job's views can resolve (None when it
    is not): the size that holds the same detail, and what the larger one costs in the bake and the
    export (seconds at ``rates``, the model's measured seconds per unit, or the defaults; bytes)."""
    ratio = texels_per_pixel(p)
    if ratio <= TEXELS_PER_PIXEL_WARN:
        return None
    low = int(BOUNDS["texture_size"][0])
    fits = math.sqrt(TEXELS_PER_PIXEL_WARN * p.texture_size**2 / ratio)
    suggested = max(low, 2 ** int(math.floor(math.log2(max(1.0, fits)))))
    if suggested >= p.texture_size:  # already the smallest size the service takes
        return None
    rates = {**DEFAULT_STAGE_RATES, **(rates or {})}
    looks = len(p.look_specs())

    def cost(size: int) -> float:
        work = stage_work(p.model_copy(update={"texture_size": size}))
        return work["bake"] * rates["bake"] + work["export"] * rates["export"]

    pixels = p.resolution * p.resolution
    fill = fill_cap(p)
    memory = bake_bytes(int(p.views) + fill, pixels, p.texture_size)
    seconds, fewer = cost(p.texture_size), cost(suggested)
    return {
        "code": "texture_size_beyond_views",
        "message": (
            f"texture_size {p.texture_size} is about {math.sqrt(ratio):.1f} times finer (per side) than "
            f"{p.views} views at {p.resolution} px resolve: most of its texels are filled between the "
            f"pixels, not seen. {suggested} holds the same detail; {p.texture_size} adds about "
            f"{max(0.0, seconds - fewer):.0f} s to the bake and export ({seconds:.0f} s against "
            f"{fewer:.0f} s{' for ' + str(looks) + ' looks' if looks > 1 else ''}) and takes about "
            f"{memory / 2**30:.1f} GiB in the bake. Raise views or resolution for detail."
        ),
        "texture_size": p.texture_size,
        "suggested_texture_size": suggested,
        "texels_per_pixel": round(ratio, 2),
        "bake_and_export_seconds": round(seconds, 1),
        "suggested_bake_and_export_seconds": round(fewer, 1),
        "bake_bytes": memory,
    }
