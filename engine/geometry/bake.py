"""Stage 8, bake: fit a texture so that rendering it reproduces the views, fill what no view saw and
dilate across UV gutters so that mipmaps do not bleed.

The fit minimizes ``sum_v sum_p w * |bilinear(T, uv) - I|^2 + lambda * |grad T|^2`` by preconditioned
conjugate gradients on the normal equations, whose matrix is assembled once from per-cell moments of
the sample points (:func:`normal_matrix`; closed form, no autograd: the uv buffers are fixed).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from engine.geometry.project import gather, splat, taps, texel_coords, weighted_pixels


@dataclass(frozen=True)
class BakeResult:
    """A fitted texture.

    texture: (C, T, T) float32, row 0 at v = 1, filled and dilated. observed: (T, T) bool texels that
    some view pixel touched. residual: final relative residual of the least-squares solve.
    """

    texture: torch.Tensor
    observed: torch.Tensor
    residual: float


def laplacian(x: torch.Tensor) -> torch.Tensor:
    """Negative 5-point Laplacian (the gradient penalty's normal operator), Neumann borders."""
    p = F.pad(x[None], (1, 1, 1, 1), mode="replicate")[0]
    return 4 * x - p[:, :-2, 1:-1] - p[:, 2:, 1:-1] - p[:, 1:-1, :-2] - p[:, 1:-1, 2:]


# the 3 x 3 neighbour offsets (row, col) of a texel, in the order of each CSR row of the normal matrix
OFFSETS = tuple((dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1))


def normal_matrix(puv: torch.Tensor, pw: torch.Tensor, size: int, lam: float) -> torch.Tensor:
    """The fit's normal matrix ``S^T W S + lam L`` as a (T*T, T*T) sparse CSR tensor, 9 entries a row.

    ``S`` samples the texture bilinearly at the points ``puv`` (P, 2) (wrapping, as :func:`taps`), ``W``
    is ``diag(pw)`` and ``L`` the Neumann 5-point Laplacian. Built from per-cell moments: a point with
    fractions (fx, fy) in the texel cell (r, c) couples its 4 corners with the products of
    ``[1 - fx, fx]`` and ``[1 - fy, fy]``, so 9 sums over the points of each cell give every coupling.
    One sparse product then replaces a gather and a scatter over all P points per CG iteration.
    """
    x, y = texel_coords(puv, size)
    x0, y0 = torch.floor(x), torch.floor(y)
    fx, fy = (x - x0).to(pw.dtype), (y - y0).to(pw.dtype)
    cell = y0.long().remainder(size) * size + x0.long().remainder(size)
    qx = ((1 - fx) ** 2, fx * (1 - fx), fx * fx)  # products of the x weights: (0,0), (0,1)=(1,0), (1,1)
    qy = ((1 - fy) ** 2, fy * (1 - fy), fy * fy)
    moments = torch.zeros(3, 3, size * size, dtype=pw.dtype, device=pw.device)
    for i in range(3):
        for j in range(3):
            moments[i, j].index_add_(0, cell, pw * qx[i] * qy[j])
    moments = moments.reshape(3, 3, size, size)
    pair = ((0, 1), (1, 2))  # product index of corner offsets (a, b) in {0, 1}
    diag = {o: torch.zeros(size, size, dtype=pw.dtype, device=pw.device) for o in OFFSETS}
    # the cell at (r, c) has corner (dy, dx) at texel (r + dy, c + dx): it adds to that texel's
    # coupling with corner (ey, ex), at offset (ey - dy, ex - dx)
    for dy in (0, 1):
        for dx in (0, 1):
            for ey in (0, 1):
                for ex in (0, 1):
                    block = moments[pair[dx][ex], pair[dy][ey]]
                    diag[(ey - dy, ex - dx)] += torch.roll(block, (dy, dx), (0, 1))
    if lam:
        rows = torch.arange(size, device=pw.device)
        inside = {
            (-1, 0): (rows > 0)[:, None].expand(size, size),
            (1, 0): (rows < size - 1)[:, None].expand(size, size),
            (0, -1): (rows > 0)[None, :].expand(size, size),
            (0, 1): (rows < size - 1)[None, :].expand(size, size),
        }
        for o, m in inside.items():  # replicate borders: a missing neighbour is the texel itself
            diag[o] = diag[o] - lam * m.to(pw.dtype)
            diag[(0, 0)] = diag[(0, 0)] + lam * m.to(pw.dtype)
    texel = torch.arange(size * size, device=pw.device).reshape(size, size)
    r, c = texel // size, texel % size
    cols = torch.stack([((r + dy) % size) * size + (c + dx) % size for dy, dx in OFFSETS], -1).reshape(-1)
    values = torch.stack([diag[o] for o in OFFSETS], -1).reshape(-1)
    crow = torch.arange(0, 9 * size * size + 1, 9, device=pw.device)
    with warnings.catch_warnings():  # CSR is "beta" in torch's words; products on it are plain kernels
        warnings.simplefilter("ignore", UserWarning)
        return torch.sparse_csr_tensor(crow, cols, values, (size * size, size * size))


def sparse_products_ok(device: torch.device) -> bool:
    """Whether the fit may use sparse matrix products here: not on CUDA in deterministic mode, where
    cuSPARSE does not promise the same sums run to run."""
    return not (device.type == "cuda" and torch.are_deterministic_algorithms_enabled())


def fit_texture(
    images: torch.Tensor,
    uv: torch.Tensor,
    weights: torch.Tensor,
    size: int,
    *,
    chart_mask: torch.Tensor | None = None,
    iterations: int = 40,
    tol: float = 5e-6,
    smoothness: float = 1e-3,
    dilate_px: int = 8,
) -> BakeResult:
    """Fit a T x T texture to view images (N, C, H, W) at uv buffers (N, H, W, 2) with weights (N, H, W).

    chart_mask: (T, T) bool texels inside UV charts; gutters outside it are dilated from the charts.
    The normal equations are solved by conjugate gradients with a Jacobi preconditioner, from the
    back-projected average (push-pull filled), for at most ``iterations`` steps or until the residual is
    ``tol`` of the right-hand side's. :func:`engine.geometry.reference.fit_texture_cg` is the plain CG it is
    tested against.
    """
    if not 1 <= size <= 8192:
        raise ValueError(f"size must be in [1, 8192], got {size}")
    if iterations < 0:
        raise ValueError(f"iterations must be >= 0, got {iterations}")
    if tol < 0:
        raise ValueError(f"tol must be >= 0, got {tol}")
    c = images.shape[1]
    # 1. the points, their taps and the right-hand side
    values, puv, pw, _ = weighted_pixels(images.float(), uv, weights.float())
    t = taps(puv, size, "bilinear")
    pw = pw.float()
    wsum = splat(pw[None], t).reshape(size, size)
    observed = wsum > 1e-6
    rhs = splat(values * pw, t).reshape(c, size, size)
    # 2. the start: the back-projected average, filled, so unobserved texels begin somewhere sensible
    x = torch.where(observed, rhs / wsum.clamp_min(1e-6), 0.0)
    x = push_pull_fill(x, observed)
    lam = smoothness * float(wsum[observed].mean()) if observed.any() else 0.0
    # 3. the normal matrix and its diagonal (the preconditioner)
    a = normal_matrix(puv, pw, size, lam)
    inv_diag = 1.0 / a.values().reshape(-1, 9)[:, OFFSETS.index((0, 0))].clamp_min(1e-12)

    if not sparse_products_ok(a.device):  # the same operator by gather and splat

        def normal_op(z: torch.Tensor) -> torch.Tensor:  # (T*T, C) -> (T*T, C)
            zt = z.T.reshape(c, size, size)
            out = splat(gather(zt, t) * pw, t).reshape(c, size, size) + lam * laplacian(zt)
            return out.reshape(c, -1).T.contiguous()

    else:

        def normal_op(z: torch.Tensor) -> torch.Tensor:  # (T*T, C) -> (T*T, C)
            return a @ z

    # 4. preconditioned conjugate gradients, one column per channel (in place: the vectors are T*T x C)
    b = rhs.reshape(c, -1).T.contiguous()
    xs = x.reshape(c, -1).T.contiguous()
    inv = inv_diag[:, None]
    r = b - normal_op(xs)
    z = r * inv
    p = z.clone()
    rz = torch.linalg.vecdot(r, z, dim=0)
    stop = (tol * b.norm(dim=0)) ** 2
    for _ in range(iterations):
        if bool((torch.linalg.vecdot(r, r, dim=0) <= stop).all()):
            break
        ap = normal_op(p)
        alpha = rz / torch.linalg.vecdot(p, ap, dim=0).clamp_min(1e-30)
        xs.addcmul_(p, alpha)
        r.addcmul_(ap, -alpha)
        torch.mul(r, inv, out=z)
        rz_new = torch.linalg.vecdot(r, z, dim=0)
        p.mul_(rz_new / rz.clamp_min(1e-30)).add_(z)
        rz = rz_new
    residual = float(((r * r).sum(0).sqrt() / b.norm(dim=0).clamp_min(1e-30)).max())
    x = xs.T.reshape(c, size, size)
    # 5. fill what no view saw, dilate into the gutters
    x = torch.where(observed, x, push_pull_fill(x, observed))
    if chart_mask is not None:
        x = dilate_gutters(x, chart_mask, dilate_px)
    return BakeResult(x.clamp(0.0, 1.0), observed, residual)


def push_pull_fill(texture: torch.Tensor, known: torch.Tensor) -> torch.Tensor:
    """Fill texels where ``known`` (T, T) is False from the known ones by a push-pull pyramid."""
    if bool(known.all()) or not bool(known.any()):
        return texture
    w = known.to(texture.dtype)[None]
    levels: list[tuple[torch.Tensor, torch.Tensor]] = []
    cur_v, cur_w = texture * w, w
    while min(cur_v.shape[-2:]) > 1:
        levels.append((cur_v, cur_w))
        h, wd = cur_v.shape[-2:]
        pad = (0, wd % 2, 0, h % 2)
        v = F.avg_pool2d(F.pad(cur_v, pad)[None], 2)[0]
        ww = F.avg_pool2d(F.pad(cur_w, pad)[None], 2)[0]
        cur_v, cur_w = v, ww
    filled = cur_v / cur_w.clamp_min(1e-12)
    for v, ww in reversed(levels):
        up = F.interpolate(filled[None], scale_factor=2, mode="bilinear", align_corners=False)[0]
        up = up[:, : v.shape[1], : v.shape[2]]
        # Texels with full weight keep their own average; partial ones blend in the coarse level.
        own = v / ww.clamp_min(1e-12)
        alpha = ww.clamp(0.0, 1.0)
        filled = alpha * own + (1 - alpha) * up
    return torch.where(known[None], texture, filled)


def dilate_gutters(texture: torch.Tensor, chart_mask: torch.Tensor, pixels: int = 8) -> torch.Tensor:
    """Overwrite gutter texels within ``pixels`` of a chart with the mean of their filled neighbours,
    ring by ring, so that bilinear and mip sampling near chart borders read chart colours."""
    if pixels <= 0:
        return texture
    filled = chart_mask.clone()
    out = torch.where(filled[None], texture, 0.0)
    kernel = torch.ones(1, 1, 3, 3, dtype=texture.dtype, device=texture.device)
    for _ in range(pixels):
        wf = filled.to(texture.dtype)[None, None]
        count = F.conv2d(F.pad(wf, (1, 1, 1, 1)), kernel)[0, 0]
        ring = (~filled) & (count > 0)
        if not bool(ring.any()):
            break
        summed = F.conv2d(F.pad(out[:, None], (1, 1, 1, 1)), kernel)[:, 0]
        out = torch.where(ring[None], summed / count.clamp_min(1), out)
        filled = filled | ring
    return torch.where(filled[None], out, texture)
