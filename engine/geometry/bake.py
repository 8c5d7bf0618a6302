"""Stage 8, bake: fit a texture so that rendering it reproduces the views, fill what no view saw and
dilate across UV gutters so that mipmaps do not bleed.

The fit minimizes ``sum_v sum_p w * |bilinear(T, uv) - I|^2 + lambda * |grad T|^2`` by preconditioned
conjugate gradients on the normal equations, assembled once over the texels the pixels touch
(:mod:`engine.geometry.bake_system`; closed form, no autograd: the uv buffers are fixed). Its memory
follows a byte budget: the points a chunk of views at a time, the texture-sized passes (the fill and
the dilation) a band of rows at a time, so a 4096² texture costs its touched texels and its bands.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from engine.costs import BAKE_POINT_BYTES, BAKE_ROW_BYTES
from engine.geometry.bake_system import CENTRE, SeenSystem, seen_system


@dataclass(frozen=True)
class BakeResult:
    """A fitted texture.

    texture: (C, T, T) float32, row 0 at v = 1, filled and dilated. observed: (T, T) bool texels that
    some view pixel touched. residual: final relative residual of the least-squares solve. touched:
    the texels in the solve; view_chunk, row_chunk: the chunks the memory budget allowed.
    """

    texture: torch.Tensor
    observed: torch.Tensor
    residual: float
    touched: int = 0
    view_chunk: int = 0
    row_chunk: int = 0


@dataclass(frozen=True)
class BakeChunks:
    """How a bake splits its work to fit ``room`` bytes: views per point chunk, rows per band."""

    views: int
    rows: int

    @classmethod
    def plan(cls, views: int, pixels: int, size: int, channels: int, room: int | None) -> BakeChunks:
        """A quarter of the room each for a chunk's points and a band's temporaries (the system and
        the texture itself take the rest); everything at once without a budget."""
        if room is None:
            return cls(views, size)
        quarter = max(1, room // 4)
        return cls(
            max(1, min(views, quarter // max(1, pixels * BAKE_POINT_BYTES))),
            max(16, min(size, quarter // max(1, BAKE_ROW_BYTES * channels * size))),
        )


@dataclass(frozen=True)
class FitOptions:
    """How :func:`fit_texture` solves: at most ``iterations`` CG steps, or until the residual is ``tol``
    of the right-hand side's; the ``smoothness`` of its regularizer; the gutter's ``dilate_px``."""

    iterations: int = 40
    tol: float = 5e-6
    smoothness: float = 1e-3
    dilate_px: int = 8


def fit_texture(
    images: torch.Tensor,
    uv: torch.Tensor,
    weights: torch.Tensor,
    size: int,
    *,
    chart_mask: torch.Tensor | None = None,
    options: FitOptions = FitOptions(),
    room: int | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> BakeResult:
    """Fit a T x T texture to view images (N, C, H, W) at uv buffers (N, H, W, 2) with weights (N, H, W).

    chart_mask: (T, T) bool texels inside UV charts; gutters outside it are dilated from the charts.
    The normal equations over the touched texels are solved by conjugate gradients with a Jacobi
    preconditioner, from the back-projected average, for at most ``options.iterations`` steps or until
    the residual is ``options.tol`` of the right-hand side's. ``room``: the bytes it may take (None: no
    limit); ``progress(done, total)`` after each chunk of views, CG step and band. The plain CG it is tested
    against is :func:`engine.geometry.reference.fit_texture_cg`.
    """
    iterations, tol, smoothness, dilate_px = (
        options.iterations,
        options.tol,
        options.smoothness,
        options.dilate_px,
    )
    if not 1 <= size <= 8192:
        raise ValueError(f"size must be in [1, 8192], got {size}")
    if iterations < 0:
        raise ValueError(f"iterations must be >= 0, got {iterations}")
    if tol < 0:
        raise ValueError(f"tol must be >= 0, got {tol}")
    n, c = images.shape[:2]
    chunks = BakeChunks.plan(n, images.shape[-2] * images.shape[-1], size, c, room)
    total = -(-n // chunks.views) + iterations + 2 * -(-size // chunks.rows)
    done = 0

    def tick(units: int = 1) -> None:
        nonlocal done
        done += units
        if progress is not None:
            progress(min(done, total), total)

    # 1. the normal equations over the texels the pixels touch
    system = seen_system(images, uv, weights, size, smoothness, chunks.views, tick)
    # 2. the start: the back-projected average, the mean colour where the weight is nil
    seen = system.weight > 1e-6
    mean = system.rhs.sum(0) / system.weight.sum().clamp_min(1e-12)
    xs = torch.where(seen[:, None], system.rhs / system.weight.clamp_min(1e-6)[:, None], mean)
    # 3. preconditioned conjugate gradients, one column per channel
    xs, residual, steps = solve(system, xs, iterations, tol, tick)
    tick(iterations - steps)
    # 4. the texture: the solve where some pixel landed, push-pull fill elsewhere, gutters dilated
    texture = torch.zeros(c, size * size, device=xs.device)
    texture[:, system.texels] = xs.T
    observed = torch.zeros(size * size, dtype=torch.bool, device=xs.device)
    observed[system.texels] = seen
    texture, observed = texture.reshape(c, size, size), observed.reshape(size, size)
    del system, xs
    fill_in_place(texture, observed, chunks.rows, tick)
    if chart_mask is not None:
        dilate_in_place(texture, chart_mask, dilate_px, chunks.rows, tick)
    if progress is not None:
        progress(total, total)
    return BakeResult(
        texture.clamp_(0.0, 1.0), observed, residual, int(observed.sum()), chunks.views, chunks.rows
    )


def sparse_products_ok(device: torch.device) -> bool:
    """Whether the fit may use sparse matrix products here: not on CUDA in deterministic mode, where
    cuSPARSE does not promise the same sums run to run."""
    return not (device.type == "cuda" and torch.are_deterministic_algorithms_enabled())


def solve(
    system: SeenSystem, xs: torch.Tensor, iterations: int, tol: float, tick: Callable[[], None]
) -> tuple[torch.Tensor, float, int]:
    """Jacobi-preconditioned CG on ``system`` from xs (A, C), in place; (x, relative residual, steps)."""
    if sparse_products_ok(system.values.device):
        matrix = system.csr()

        def normal_op(z: torch.Tensor) -> torch.Tensor:
            return matrix @ z

    else:
        normal_op = system.gather_product
    b = system.rhs
    inv = (1.0 / system.values[:, CENTRE].clamp_min(1e-12))[:, None]
    r = b - normal_op(xs)
    z = r * inv
    p = z.clone()
    rz, rr = dots(r, z), dots(r, r)
    stop = (tol * b.norm(dim=0)) ** 2
    steps = 0
    for _ in range(iterations):
        if bool((rr <= stop).all()):
            break
        ap = normal_op(p)
        alpha = rz / dots(p, ap).clamp_min(1e-30)
        xs.addcmul_(p, alpha)
        r.addcmul_(ap, -alpha)
        torch.mul(r, inv, out=z)
        rz_new, rr = dots(r, z), dots(r, r)
        p.mul_(rz_new / rz.clamp_min(1e-30)).add_(z)
        rz = rz_new
        steps += 1
        tick()
    residual = float((rr.sqrt() / b.norm(dim=0).clamp_min(1e-30)).max()) if len(b) else 0.0
    return xs, residual, steps


def dots(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Column-wise dot products of two (A, C) tensors, as the diagonal of one small matrix product
    (about twice as fast as ``vecdot`` over the long axis on a CPU)."""
    return (a.T @ b).diagonal()


def bands(size: int, rows: int) -> list[tuple[int, int]]:
    """Row bands [a, b) of at most ``rows`` rows (an even count, for the 2 x 2 pyramid) over ``size``."""
    rows = max(2, rows - rows % 2)
    return [(a, min(size, a + rows)) for a in range(0, size, rows)]


def push_pull_fill(texture: torch.Tensor, known: torch.Tensor) -> torch.Tensor:
    """Fill texels where ``known`` (T, T) is False from the known ones by a push-pull pyramid."""
    return fill_in_place(texture.clone(), known)


def fill_in_place(
    texture: torch.Tensor,
    known: torch.Tensor,
    rows: int | None = None,
    tick: Callable[[], None] | None = None,
) -> torch.Tensor:
    """:func:`push_pull_fill` into ``texture`` (C, T, T) itself, its full-size level a band of ``rows``
    rows at a time (the pyramid below it is a quarter of the size and smaller). The full-size level of
    a binary mask keeps the known texels and takes the upsampled coarse level elsewhere, so the bands
    give the same texels as one pass."""
    h, w = known.shape
    bounds = bands(h, rows or h)
    if bool(known.all()) or not bool(known.any()):
        return texture
    c = texture.shape[0]
    h2, w2 = -(-h // 2), -(-w // 2)
    half_v = torch.empty(c, h2, w2, dtype=texture.dtype, device=texture.device)
    half_w = torch.empty(1, h2, w2, dtype=texture.dtype, device=texture.device)
    for a, b in bounds:  # the first coarse level, band by band (a and b are even)
        wk = known[a:b].to(texture.dtype)[None]
        pad = (0, w % 2, 0, (b - a) % 2)
        half_v[:, a // 2 : -(-b // 2)] = F.avg_pool2d(F.pad(texture[:, a:b] * wk, pad)[None], 2)[0]
        half_w[:, a // 2 : -(-b // 2)] = F.avg_pool2d(F.pad(wk, pad)[None], 2)[0]
    coarse = pull(half_v, half_w)
    del half_v, half_w
    for a, b in bounds:  # the full-size level: upsample the coarse fill where nothing is known
        lo, hi = max(0, a // 2 - 1), min(h2, b // 2 + 2)
        up = F.interpolate(coarse[None, :, lo:hi], scale_factor=2, mode="bilinear", align_corners=False)[0]
        up = up[:, a - 2 * lo : b - 2 * lo, :w]
        band = texture[:, a:b]
        band.copy_(torch.where(known[a:b][None], band, up))
        if tick is not None:
            tick()
    return texture


def pull(v: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """The push-pull pyramid from one level's weighted sums v (C, h, w) and weights w (1, h, w): each
    texel its own average where its weight is full, blended with the coarser level's where partial."""
    levels: list[tuple[torch.Tensor, torch.Tensor]] = []
    cur_v, cur_w = v, w
    while min(cur_v.shape[-2:]) > 1:
        levels.append((cur_v, cur_w))
        h, wd = cur_v.shape[-2:]
        pad = (0, wd % 2, 0, h % 2)
        cur_v = F.avg_pool2d(F.pad(cur_v, pad)[None], 2)[0]
        cur_w = F.avg_pool2d(F.pad(cur_w, pad)[None], 2)[0]
    filled = cur_v / cur_w.clamp_min(1e-12)
    for lv, lw in reversed(levels):
        up = F.interpolate(filled[None], scale_factor=2, mode="bilinear", align_corners=False)[0]
        up = up[:, : lv.shape[1], : lv.shape[2]]
        own = lv / lw.clamp_min(1e-12)
        alpha = lw.clamp(0.0, 1.0)
        filled = alpha * own + (1 - alpha) * up
    return filled


def dilate_gutters(texture: torch.Tensor, chart_mask: torch.Tensor, pixels: int = 8) -> torch.Tensor:
    """Overwrite gutter texels within ``pixels`` of a chart with the mean of their filled neighbours,
    ring by ring, so that bilinear and mip sampling near chart borders read chart colours."""
    return dilate_in_place(texture.clone(), chart_mask, pixels)


def dilate_in_place(
    texture: torch.Tensor,
    chart_mask: torch.Tensor,
    pixels: int = 8,
    rows: int | None = None,
    tick: Callable[[], None] | None = None,
) -> torch.Tensor:
    """:func:`dilate_gutters` into ``texture`` itself, a band of ``rows`` rows at a time with
    ``pixels`` rows of margin each side: a ring reaches one texel further, so the band's own rows are
    those of one pass. Only chart texels are read, and the bands never change them."""
    h = chart_mask.shape[0]
    for a, b in bands(h, rows or h):
        lo, hi = max(0, a - pixels), min(h, b + pixels)
        out = dilate_band(texture[:, lo:hi], chart_mask[lo:hi], pixels)
        texture[:, a:b] = out[:, a - lo : b - lo]
        if tick is not None:
            tick()
    return texture


def dilate_band(texture: torch.Tensor, chart_mask: torch.Tensor, pixels: int) -> torch.Tensor:
    """:func:`dilate_gutters` of one band: the rings are found on the mask, and only their texels'
    colours are computed (a gutter is thin: its rings are a small share of the texels)."""
    if pixels <= 0:
        return texture
    c, h, w = texture.shape
    filled = chart_mask.clone()
    out = torch.where(filled[None], texture, 0.0).reshape(c, -1)
    for _ in range(pixels):
        count = box3(filled.to(torch.uint8)[None])[0]
        ring = (~filled) & (count > 0)
        at = torch.nonzero(ring.reshape(-1))[:, 0]
        if not len(at):
            break
        if len(at) * 8 > h * w:  # a wide ring (a speckled mask): the dense sums cost less
            summed = box3(out.reshape(c, h, w)).reshape(c, -1)[:, at]
            out[:, at] = summed / count.reshape(-1)[at].to(texture.dtype)
            filled = filled | ring
            continue
        r, col = at // w, at % w
        acc = torch.zeros(c, len(at), dtype=texture.dtype, device=texture.device)
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                rr, cc = r + dy, col + dx
                inside = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
                near = (rr.clamp(0, h - 1) * w + cc.clamp(0, w - 1))[inside]
                acc[:, inside] += out[:, near]  # zero where not yet filled
        out[:, at] = acc / count.reshape(-1)[at].to(texture.dtype)
        filled = filled | ring
    return torch.where(filled[None], out.reshape(c, h, w), texture)


def box3(x: torch.Tensor) -> torch.Tensor:
    """The sum over each texel's 3 x 3 neighbourhood of x (..., H, W), zero beyond the border, as two
    1-D passes of shifted adds."""
    p = F.pad(x, (1, 1, 1, 1))
    s = p[..., :-2, :] + p[..., 1:-1, :] + p[..., 2:, :]
    return s[..., :-2] + s[..., 1:-1] + s[..., 2:]
