"""Plain reference implementations of the projection kernels, pixel by pixel in numpy.

Slow on purpose and written straight from the definitions; the tests compare the batched kernels in
:mod:`engine.geometry.project` against these on small inputs.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import torch

    from engine.geometry.bake import BakeResult
    from engine.meshdata import Mesh


def sample_reference(texture: np.ndarray, uv: np.ndarray, mode: str) -> np.ndarray:
    """Sample a (C, T, T) texture at uv (N, H, W, 2) -> (N, C, H, W), wrapping addressing."""
    c, t, _ = texture.shape
    n, h, w, _ = uv.shape
    out = np.zeros((n, c, h, w))
    for i in range(n):
        for y in range(h):
            for x in range(w):
                u, v = uv[i, y, x]
                px, py = u * t - 0.5, (1.0 - v) * t - 0.5  # texel centres at integers
                if mode == "nearest":
                    col, row = math.floor(px + 0.5) % t, math.floor(py + 0.5) % t
                    out[i, :, y, x] = texture[:, row, col]
                    continue
                x0, y0 = math.floor(px), math.floor(py)
                fx, fy = px - x0, py - y0
                acc = np.zeros(c)
                for dy, wy in ((0, 1 - fy), (1, fy)):
                    for dx, wx in ((0, 1 - fx), (1, fx)):
                        acc += wx * wy * texture[:, (y0 + dy) % t, (x0 + dx) % t]
                out[i, :, y, x] = acc
    return out


def backproject_reference(
    images: np.ndarray, uv: np.ndarray, weights: np.ndarray, size: int, mode: str
) -> tuple[np.ndarray, np.ndarray]:
    """(value sum (C, T, T), weight sum (T, T)): each pixel adds weight * tap * value to its taps."""
    n, c, h, w = images.shape
    value = np.zeros((c, size, size))
    weight = np.zeros((size, size))
    for i in range(n):
        for y in range(h):
            for x in range(w):
                wt = weights[i, y, x]
                if wt <= 0:
                    continue
                u, v = uv[i, y, x]
                px, py = u * size - 0.5, (1.0 - v) * size - 0.5
                if mode == "nearest":
                    taps = [(math.floor(py + 0.5), math.floor(px + 0.5), 1.0)]
                else:
                    x0, y0 = math.floor(px), math.floor(py)
                    fx, fy = px - x0, py - y0
                    taps = [
                        (y0, x0, (1 - fx) * (1 - fy)),
                        (y0, x0 + 1, fx * (1 - fy)),
                        (y0 + 1, x0, (1 - fx) * fy),
                        (y0 + 1, x0 + 1, fx * fy),
                    ]
                for row, col, tw in taps:
                    value[:, row % size, col % size] += wt * tw * images[i, :, y, x]
                    weight[row % size, col % size] += wt * tw
    return value, weight


def sh_basis_reference(direction: np.ndarray, order: int) -> np.ndarray:
    """Real SH of one unit direction, written out term by term."""
    x, y, z = direction
    terms = [0.282094791773878]
    if order >= 1:
        terms += [0.488602511902920 * y, 0.488602511902920 * z, 0.488602511902920 * x]
    if order >= 2:
        terms += [
            1.092548430592079 * x * y,
            1.092548430592079 * y * z,
            0.315391565252520 * (3 * z * z - 1),
            1.092548430592079 * x * z,
            0.546274215296040 * (x * x - y * y),
        ]
    return np.asarray(terms)


def sh_lstsq_reference(
    images: np.ndarray,
    uv: np.ndarray,
    weights: np.ndarray,
    view_dirs: np.ndarray,
    size: int,
    order: int,
    ridge: float,
) -> np.ndarray:
    """(K, C, T, T) per-texel weighted least squares with nearest taps, solved texel by texel."""
    n, c, h, w = images.shape
    k = (order + 1) ** 2
    rows: dict[tuple[int, int], list[tuple[np.ndarray, np.ndarray, float]]] = {}
    for i in range(n):
        basis = sh_basis_reference(view_dirs[i], order)
        for y in range(h):
            for x in range(w):
                wt = weights[i, y, x]
                if wt <= 0:
                    continue
                u, v = uv[i, y, x]
                col = math.floor(u * size) % size
                row = math.floor((1.0 - v) * size) % size
                rows.setdefault((row, col), []).append((basis, images[i, :, y, x], wt))
    out = np.zeros((k, c, size, size))
    reg = np.ones(k)
    reg[0] = 0.0
    for (row, col), obs in rows.items():
        a = sum(wt * np.outer(b, b) for b, _, wt in obs)
        rhs = sum(wt * np.outer(b, val) for b, val, wt in obs)
        total = sum(wt for _, _, wt in obs)
        a = a + ridge * total * np.diag(reg)
        out[:, :, row, col] = np.linalg.solve(a, rhs)
    return out


def seam_figure_loop(mesh: Mesh, texture: torch.Tensor) -> float:
    """:func:`engine.pipeline.bake.seam_figure` as a plain loop over faces and edges (a dict of open
    edges)."""
    import torch

    from engine.geometry.project import sample_texture

    pos = np.round(mesh.vertices / (np.abs(mesh.vertices).max() + 1e-12), 6)
    _, pos_id = np.unique(pos, axis=0, return_inverse=True)
    pos_id = pos_id.reshape(-1)
    edges: dict[tuple[int, int], tuple[int, int]] = {}
    pairs = []
    faces = mesh.faces
    for tri in faces:
        for a, b in ((tri[0], tri[1]), (tri[1], tri[2]), (tri[2], tri[0])):
            pa, pb = int(pos_id[a]), int(pos_id[b])
            key = (pa, pb) if pa < pb else (pb, pa)
            ends = (a, b) if pa < pb else (b, a)
            if key in edges:
                other = edges.pop(key)
                pairs.append((other, ends))
            else:
                edges[key] = ends
    uv = mesh.uv
    seams = [
        (e1, e2)
        for e1, e2 in pairs
        if not (np.allclose(uv[e1[0]], uv[e2[0]]) and np.allclose(uv[e1[1]], uv[e2[1]]))
    ]
    if not seams:
        return 0.0
    ts = np.array([0.25, 0.5, 0.75])
    side = []
    for e1, e2 in seams:
        for ends in (e1, e2):
            a, b = uv[ends[0]], uv[ends[1]]
            side.append(a[None] + ts[:, None] * (b - a)[None])
    pts = torch.from_numpy(np.asarray(side, np.float64).reshape(len(seams), 2, len(ts), 2))
    vals = sample_texture(texture.double(), pts.reshape(1, -1, 1, 2)).reshape(3, len(seams), 2, len(ts))
    return float((vals[:, :, 0] - vals[:, :, 1]).abs().mean())


def laplacian_within(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """The graph Laplacian of a (C, T, T) texture over the 4-neighbour edges whose two texels are both
    in ``mask`` (T, T), none across the texture's border: the fit's smoothness operator."""
    import torch

    out = torch.zeros_like(x)
    edge = (mask[:-1] & mask[1:]).to(x.dtype)  # texel (r, c) and (r + 1, c)
    d = (x[:, :-1] - x[:, 1:]) * edge
    out[:, :-1] += d
    out[:, 1:] -= d
    edge = (mask[:, :-1] & mask[:, 1:]).to(x.dtype)  # texel (r, c) and (r, c + 1)
    d = (x[:, :, :-1] - x[:, :, 1:]) * edge
    out[:, :, :-1] += d
    out[:, :, 1:] -= d
    return out


def fit_texture_cg(
    images: torch.Tensor,
    uv: torch.Tensor,
    weights: torch.Tensor,
    size: int,
    *,
    chart_mask: torch.Tensor | None = None,
    iterations: int = 60,
    smoothness: float = 1e-3,
    dilate_px: int = 8,
) -> BakeResult:
    """:func:`engine.geometry.bake.fit_texture` as plain conjugate gradients over the whole texture,
    gathering and splatting every sample point in each iteration, with the smoothness term between
    texels that some pixel's taps touch (the others are filled by push-pull afterwards)."""
    import torch

    from engine.geometry.bake import BakeResult, dilate_gutters, push_pull_fill
    from engine.geometry.project import gather, splat, taps, weighted_pixels

    if not 1 <= size <= 8192:
        raise ValueError(f"size must be in [1, 8192], got {size}")
    if iterations < 0:
        raise ValueError(f"iterations must be >= 0, got {iterations}")
    c = images.shape[1]
    values, puv, pw, _ = weighted_pixels(images.float(), uv, weights.float())
    t = taps(puv, size, "bilinear")
    pw = pw.float()
    wsum = splat(pw[None], t).reshape(size, size)
    observed = wsum > 1e-6
    touched = torch.zeros(size * size, dtype=torch.bool)
    touched[t.index.reshape(-1)] = True
    touched = touched.reshape(size, size)
    rhs = splat(values * pw, t).reshape(c, size, size)
    # Start from the back-projected average, filled, so unobserved texels begin somewhere sensible.
    x = torch.where(observed, rhs / wsum.clamp_min(1e-6), 0.0)
    x = push_pull_fill(x, observed)
    lam = smoothness * float(wsum[observed].mean()) if observed.any() else 0.0

    def normal_op(z: torch.Tensor) -> torch.Tensor:
        sampled = gather(z, t) * pw
        return splat(sampled, t).reshape(c, size, size) + lam * laplacian_within(z, touched)

    r = rhs - normal_op(x)
    p = r.clone()
    rs = (r * r).sum(dim=(1, 2))
    rs0 = rs.clamp_min(1e-30)
    for _ in range(iterations):
        ap = normal_op(p)
        alpha = rs / (p * ap).sum(dim=(1, 2)).clamp_min(1e-30)
        x = x + alpha[:, None, None] * p
        r = r - alpha[:, None, None] * ap
        rs_new = (r * r).sum(dim=(1, 2))
        if bool((rs_new / rs0 < 1e-10).all()):
            rs = rs_new
            break
        p = r + (rs_new / rs.clamp_min(1e-30))[:, None, None] * p
        rs = rs_new
    residual = float((rs / rs0).sqrt().max())
    x = torch.where(observed, x, push_pull_fill(x, observed))
    if chart_mask is not None:
        x = dilate_gutters(x, chart_mask, dilate_px)
    return BakeResult(x.clamp(0.0, 1.0), observed, residual)


def dilate_gutters_conv(texture: torch.Tensor, chart_mask: torch.Tensor, pixels: int = 8) -> torch.Tensor:
    """:func:`engine.geometry.bake.dilate_gutters` as dense 3 x 3 convolutions over the whole texture,
    ring by ring."""
    import torch
    import torch.nn.functional as F

    filled = chart_mask.clone()
    out = torch.where(filled[None], texture, 0.0)
    kernel = torch.ones(1, 1, 3, 3, dtype=texture.dtype)
    for _ in range(pixels):
        count = F.conv2d(F.pad(filled.to(texture.dtype)[None, None], (1, 1, 1, 1)), kernel)[0, 0]
        ring = (~filled) & (count > 0)
        summed = F.conv2d(F.pad(out[:, None], (1, 1, 1, 1)), kernel)[:, 0]
        out = torch.where(ring[None], summed / count.clamp_min(1), out)
        filled = filled | ring
    return torch.where(filled[None], out, texture)
