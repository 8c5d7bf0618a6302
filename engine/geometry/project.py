"""Stage 5 and the projection ops: view weights, texture sampling at rasterized uv buffers, back-projection
(the adjoint of sampling) into texture space, and weighted least squares for spherical-harmonic textures.

Conventions: a texture is (C, T, T) with row 0 at v = 1 (the top of the image); uv buffers are
(N, H, W, 2) in the OpenGL convention (v up); view images are (N, C, H, W). UVs outside [0, 1] wrap.
The kernels index texels directly (gather / index_add) so that sampling and back-projection share the
same taps; :mod:`engine.geometry.reference` keeps plain loop versions that the tests compare against.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch

SAMPLE_MODES = ("nearest", "bilinear")


@dataclass(frozen=True)
class Taps:
    """Texel taps of P sample points in a T x T texture.

    index: (P, K) int64 flat texel indices (row * T + col). weight: (P, K) float32 interpolation weights
    summing to 1 per point; K is 1 for nearest and 4 for bilinear.
    """

    index: torch.Tensor
    weight: torch.Tensor
    size: int


def texel_coords(uv: torch.Tensor, size: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Continuous texel coordinates (x right, y down) of uv points; texel centres are at integers."""
    u = uv[..., 0].to(torch.float64)
    v = uv[..., 1].to(torch.float64)
    return u * size - 0.5, (1.0 - v) * size - 0.5


def taps(uv: torch.Tensor, size: int, mode: str = "bilinear") -> Taps:
    """Taps for uv points (..., 2) flattened to P points; wrapping (repeat) addressing."""
    if mode not in SAMPLE_MODES:
        raise ValueError(f"mode must be one of {SAMPLE_MODES}, got {mode!r}")
    if size < 1:
        raise ValueError(f"size must be >= 1, got {size}")
    x, y = texel_coords(uv.reshape(-1, 2), size)
    if mode == "nearest":
        col = torch.floor(x + 0.5).long().remainder(size)
        row = torch.floor(y + 0.5).long().remainder(size)
        ones = torch.ones(col.shape + (1,), dtype=torch.float32, device=col.device)
        return Taps((row * size + col)[:, None], ones, size)
    x0, y0 = torch.floor(x), torch.floor(y)
    fx, fy = (x - x0).float(), (y - y0).float()
    c0, r0 = x0.long().remainder(size), y0.long().remainder(size)
    c1, r1 = (c0 + 1).remainder(size), (r0 + 1).remainder(size)
    index = torch.stack([r0 * size + c0, r0 * size + c1, r1 * size + c0, r1 * size + c1], dim=1)
    weight = torch.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], dim=1)
    return Taps(index, weight, size)


def gather(texture: torch.Tensor, t: Taps) -> torch.Tensor:
    """(C, P) values of a (C, T, T) texture at the taps; differentiable in ``texture``."""
    flat = texture.reshape(texture.shape[0], -1)
    return (flat[:, t.index] * t.weight.to(flat.dtype)).sum(dim=-1)


def splat(values: torch.Tensor, t: Taps) -> torch.Tensor:
    """(C, T*T) adjoint of :func:`gather`: scatter (C, P) values into texels with the tap weights."""
    c = values.shape[0]
    out = torch.zeros(c, t.size * t.size, dtype=values.dtype, device=values.device)
    contrib = values[:, :, None] * t.weight.to(values.dtype)[None]
    out.index_add_(1, t.index.reshape(-1), contrib.reshape(c, -1))
    return out


def sample_texture(texture: torch.Tensor, uv: torch.Tensor, mode: str = "bilinear") -> torch.Tensor:
    """Sample a (C, T, T) texture at uv buffers (N, H, W, 2) -> (N, C, H, W); differentiable."""
    if texture.ndim != 3 or texture.shape[1] != texture.shape[2]:
        raise ValueError(f"texture must be (C, T, T), got {tuple(texture.shape)}")
    n, h, w, _ = uv.shape
    values = gather(texture, taps(uv, texture.shape[1], mode))
    return values.reshape(texture.shape[0], n, h, w).permute(1, 0, 2, 3)


def view_weights(
    normal: torch.Tensor,
    mask: torch.Tensor,
    view_dirs: torch.Tensor,
    *,
    power: float = 1.0,
    view_weight: Sequence[float] | torch.Tensor | None = None,
) -> torch.Tensor:
    """(N, H, W) per-pixel weights: |cos(normal, view direction)| ** power * view weight * mask.

    The absolute cosine keeps meshes with flipped or inconsistent winding usable.
    """
    if not 0.0 <= power <= 16.0:
        raise ValueError(f"power must be in [0, 16], got {power}")
    cos = (normal * view_dirs[:, None, None, :].to(normal.dtype)).sum(-1).abs().clamp(0.0, 1.0)
    w = cos.pow(power) * mask.to(cos.dtype)
    if view_weight is not None:
        w = w * torch.as_tensor(view_weight, dtype=w.dtype, device=w.device)[:, None, None]
    return w


@dataclass(frozen=True)
class BackProjection:
    """Weighted sums of view images in texture space.

    value: (C, T, T) sum of weight * value. weight: (T, T) sum of weights.
    """

    value: torch.Tensor
    weight: torch.Tensor

    def average(self, eps: float = 1e-8) -> torch.Tensor:
        """(C, T, T) weighted average; 0 where no view contributed."""
        return torch.where(self.weight > eps, self.value / self.weight.clamp_min(eps), 0.0)

    @property
    def seen(self) -> torch.Tensor:
        """(T, T) bool: texels some view contributed to."""
        return self.weight > 1e-8


def weighted_pixels(images: torch.Tensor, uv: torch.Tensor, weights: torch.Tensor):
    """Flatten the pixels with positive weight: values (C, P), uv (P, 2), weights (P,), view index (P,)."""
    sel = weights > 0
    view = torch.nonzero(sel, as_tuple=True)[0]
    values = images.permute(1, 0, 2, 3)[:, sel]
    return values, uv[sel], weights[sel], view


def backproject(
    images: torch.Tensor, uv: torch.Tensor, weights: torch.Tensor, size: int, mode: str = "bilinear"
) -> BackProjection:
    """Back-project view images (N, C, H, W) into a T x T texture with per-pixel weights (N, H, W)."""
    if images.shape[0] != uv.shape[0] or images.shape[2:] != uv.shape[1:3] or weights.shape != uv.shape[:3]:
        raise ValueError(
            f"images {tuple(images.shape)}, uv {tuple(uv.shape)} and weights {tuple(weights.shape)} disagree"
        )
    values, puv, pw, _ = weighted_pixels(images, uv, weights)
    t = taps(puv, size, mode)
    c = images.shape[1]
    summed = splat(values * pw.to(values.dtype), t).reshape(c, size, size)
    wsum = splat(pw[None].to(values.dtype), t).reshape(size, size)
    return BackProjection(summed, wsum)


# --------------------------------------------------------------------------------------------------
# spherical harmonics


def sh_num_coeffs(order: int) -> int:
    if order not in (0, 1, 2):
        raise ValueError(f"order must be 0, 1 or 2, got {order}")
    return (order + 1) ** 2


def sh_basis(dirs: torch.Tensor, order: int) -> torch.Tensor:
    """Real spherical harmonics of unit directions (..., 3) -> (..., (order + 1) ** 2)."""
    k = sh_num_coeffs(order)
    x, y, z = dirs[..., 0], dirs[..., 1], dirs[..., 2]
    out = [torch.full_like(x, 0.5 / math.sqrt(math.pi))]
    if order >= 1:
        c1 = math.sqrt(3.0 / (4.0 * math.pi))
        out += [c1 * y, c1 * z, c1 * x]
    if order >= 2:
        c2 = 0.5 * math.sqrt(15.0 / math.pi)
        out += [
            c2 * x * y,
            c2 * y * z,
            0.25 * math.sqrt(5.0 / math.pi) * (3.0 * z * z - 1.0),
            c2 * x * z,
            0.5 * c2 * (x * x - y * y),
        ]
    return torch.stack(out[:k], dim=-1)


@dataclass(frozen=True)
class SHTexture:
    """Spherical-harmonic coefficients per texel.

    coeffs: (K, C, T, T) with K = (order + 1) ** 2. weight: (T, T) total observation weight.
    """

    coeffs: torch.Tensor
    weight: torch.Tensor

    @property
    def order(self) -> int:
        return int(round(math.sqrt(self.coeffs.shape[0]))) - 1

    def evaluate(self, direction: torch.Tensor) -> torch.Tensor:
        """(C, T, T) texture seen from one unit direction (3,)."""
        basis = sh_basis(direction.to(self.coeffs.dtype), self.order)
        return torch.einsum("k,kctu->ctu", basis, self.coeffs)


@dataclass(frozen=True)
class _SHSums:
    """Per-view sums over the M texels that some pixel touched.

    texels: (M,) flat texel indices. weight: (N, M) weight sums. value: (C, N, M) weighted value sums.
    """

    texels: torch.Tensor
    weight: torch.Tensor
    value: torch.Tensor
    size: int


def _sh_accumulate(images, uv, weights, size: int, mode: str) -> _SHSums:
    """Per-view weighted sums in texture space, over touched texels only (float64)."""
    n, c = images.shape[:2]
    values, puv, pw, view = weighted_pixels(images, uv, weights)
    t = taps(puv, size, mode)
    tw = t.weight.to(torch.float64) * pw[:, None].to(torch.float64)  # (P, K)
    touched = torch.zeros(size * size, dtype=torch.bool)
    touched[t.index.reshape(-1)] = True
    texels = torch.nonzero(touched, as_tuple=True)[0]
    lut = torch.full((size * size,), -1, dtype=torch.long)
    lut[texels] = torch.arange(len(texels))
    m = len(texels)
    flat_index = (view[:, None] * m + lut[t.index]).reshape(-1)
    weight = torch.zeros(n * m, dtype=torch.float64).index_add_(0, flat_index, tw.reshape(-1))
    vv = (values.to(torch.float64)[:, :, None] * tw[None]).reshape(c, -1)
    value = torch.zeros(c, n * m, dtype=torch.float64).index_add_(1, flat_index, vv)
    return _SHSums(texels, weight.reshape(n, m), value.reshape(c, n, m), size)


def _sh_solve(sums: _SHSums, basis: torch.Tensor, ridge: float) -> torch.Tensor:
    """(K, C, T*T) coefficients from the per-view sums and each view's SH basis (N, K)."""
    n, k = basis.shape
    c, _, m = sums.value.shape
    total = sums.weight.sum(0)  # (M,)
    ok = total > 1e-12
    coeffs = torch.zeros(k, c, sums.size * sums.size, dtype=torch.float64)
    if k == 1:
        sol = (sums.value.sum(1) / (total.clamp_min(1e-12) * basis[0, 0]))[None]  # (1, C, M)
    else:
        outer = (basis[:, :, None] * basis[:, None, :]).reshape(n, k * k)
        a = (sums.weight.T @ outer).reshape(m, k, k)  # sum_views W * Y Y^T
        b = torch.einsum("cnm,nk->mkc", sums.value, basis)  # sum_views W * Y * value
        reg = torch.ones(k, dtype=torch.float64)
        reg[0] = 0.0
        a = a + ridge * total[:, None, None] * torch.diag(reg)[None]
        a = a + torch.diag_embed((~ok).to(torch.float64)[:, None].expand(m, k))  # keep unseen solvable
        sol = torch.linalg.solve(a, b).permute(1, 2, 0)  # (K, C, M)
    coeffs[:, :, sums.texels] = torch.where(ok, sol, 0.0)
    return coeffs


def _sh_weight(sums: _SHSums) -> torch.Tensor:
    total = torch.zeros(sums.size * sums.size, dtype=torch.float64)
    total[sums.texels] = sums.weight.sum(0)
    return total


def sh_lstsq(
    images: torch.Tensor,
    uv: torch.Tensor,
    weights: torch.Tensor,
    view_dirs: torch.Tensor,
    size: int,
    order: int,
    *,
    mode: str = "nearest",
    ridge: float = 1e-3,
) -> SHTexture:
    """Per-texel weighted least squares for SH coefficients of the view direction.

    Minimizes sum_views sum_pixels w * (SH(d_view) . c - value)^2 + ridge * W * |c_(l>0)|^2 per texel,
    where W is the texel's total weight: the ridge touches only l > 0, so a texel seen from too few
    directions falls back to the order-0 (view-independent) answer instead of an arbitrary one.
    """
    return sh_fuse(images, uv, weights, view_dirs, size, order, 0.0, SHSolve(mode, ridge))


@dataclass(frozen=True)
class SHSolve:
    """How the SH least squares solve: the taps' ``mode`` and the ``ridge`` on the l > 0 coefficients
    (:func:`sh_lstsq`)."""

    mode: str = "nearest"
    ridge: float = 1e-3


def sh_fuse(
    images: torch.Tensor,
    uv: torch.Tensor,
    weights: torch.Tensor,
    view_dirs: torch.Tensor,
    size: int,
    order: int,
    alpha: float,
    solve: SHSolve = SHSolve(),
) -> SHTexture:
    """The paper's update ``U = (1 - alpha) * LSQ_order_N + alpha * LSQ_order_0`` from one accumulation."""
    mode, ridge = solve.mode, solve.ridge
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must be in [0, 1], got {alpha}")
    sh_num_coeffs(order)
    sums = _sh_accumulate(images, uv, weights, size, mode)
    dirs = view_dirs.to(torch.float64)
    if order == 0:
        coeffs = _sh_solve(sums, sh_basis(dirs, 0), ridge)
    else:
        coeffs = (1.0 - alpha) * _sh_solve(sums, sh_basis(dirs, order), ridge)
        if alpha > 0.0:
            coeffs[0] += alpha * _sh_solve(sums, sh_basis(dirs, 0), ridge)[0]
    total = _sh_weight(sums)
    k, c = coeffs.shape[:2]
    return SHTexture(
        coeffs.reshape(k, c, size, size).to(images.dtype), total.reshape(size, size).to(images.dtype)
    )


def render_sh(
    sh: SHTexture, uv: torch.Tensor, view_dirs: torch.Tensor, mode: str = "nearest"
) -> torch.Tensor:
    """Render an SH texture at uv buffers (N, H, W, 2) from each view's direction -> (N, C, H, W)."""
    k, c, t_, _ = sh.coeffs.shape
    flat = sh.coeffs.reshape(k * c, t_, t_)
    sampled = sample_texture(flat, uv, mode).reshape(uv.shape[0], k, c, *uv.shape[1:3])
    basis = sh_basis(view_dirs.to(sampled.dtype), sh.order)  # (N, K)
    return torch.einsum("nk,nkchw->nchw", basis, sampled)


def psnr(a: torch.Tensor, b: torch.Tensor, mask: torch.Tensor | None = None, peak: float = 1.0) -> float:
    """PSNR in dB between images (..., C, H, W) over mask (..., H, W) pixels (all when None); identical
    images give 100 dB."""
    diff = (a.to(torch.float64) - b.to(torch.float64)) ** 2
    if mask is not None:
        m = mask.to(torch.float64).unsqueeze(-3).expand_as(diff)
        count = float(m.sum())
        if count == 0:
            return float("nan")
        mse = float((diff * m).sum()) / count
    else:
        mse = float(diff.mean())
    return 100.0 if mse <= peak * peak * 1e-10 else 10.0 * math.log10(peak * peak / mse)


class SHProjector:
    """The diffusion loop's fast path for fixed views: uv buffers, weights and directions do not change
    between steps, so the taps, the texel bookkeeping and each texel's normal matrix (and its inverse)
    are computed once. ``fuse`` equals :func:`sh_fuse` and ``render`` equals :func:`render_sh` with
    nearest taps; the tests compare them.

    uv: (N, H, W, 2). weights: (N, H, W). view_dirs: (N, 3). size: T of the latent texture. The set-up
    runs once on the CPU in float64; render and fuse run on ``device`` in float64 on the CPU and float32
    elsewhere (each texel's K x K inverse is well conditioned by the ridge, and GPUs are slow at float64).
    """

    def __init__(
        self,
        uv: torch.Tensor,
        weights: torch.Tensor,
        view_dirs: torch.Tensor,
        size: int,
        order: int,
        alpha: float,
        *,
        ridge: float = 1e-3,
        device: torch.device | str = "cpu",
    ) -> None:
        if not 0.0 <= alpha <= 1.0:
            raise ValueError(f"alpha must be in [0, 1], got {alpha}")
        uv, weights, view_dirs = uv.cpu(), weights.cpu(), view_dirs.cpu()
        self.k = sh_num_coeffs(order)
        self.order, self.alpha, self.size = order, alpha, size
        self.shape = uv.shape[:3]
        n = uv.shape[0]
        dirs = view_dirs.to(torch.float64)
        self.basis = sh_basis(dirs, order)  # (N, K)
        # rendering: every pixel's texel
        self.render_index = taps(uv, size, "nearest").index[:, 0]  # (N*H*W,)
        self.pixel_view = torch.arange(n).repeat_interleave(self.shape[1] * self.shape[2])
        self.pixel_basis = self.basis[self.pixel_view].T.contiguous()  # (K, P)
        # fusing: the pixels with weight, their texels, compacted to the M touched texels
        sel = (weights > 0).reshape(-1)
        self.sel = torch.nonzero(sel, as_tuple=True)[0]
        texel = self.render_index[self.sel]
        touched = torch.zeros(size * size, dtype=torch.bool)
        touched[texel] = True
        self.texels = torch.nonzero(touched, as_tuple=True)[0]
        lut = torch.full((size * size,), -1, dtype=torch.long)
        lut[self.texels] = torch.arange(len(self.texels))
        m = len(self.texels)
        self.m = m
        self.flat = self.pixel_view[self.sel] * m + lut[texel]
        self.w = weights.reshape(-1)[self.sel].to(torch.float64)
        per_view_w = torch.zeros(n * m, dtype=torch.float64).index_add_(0, self.flat, self.w).reshape(n, m)
        self.total = per_view_w.sum(0)
        # order 0: the weighted mean; order N: a fixed K x K normal matrix per texel, inverted once
        if self.k > 1:
            outer = (self.basis[:, :, None] * self.basis[:, None, :]).reshape(n, self.k * self.k)
            a = (per_view_w.T @ outer).reshape(m, self.k, self.k)
            reg = torch.ones(self.k, dtype=torch.float64)
            reg[0] = 0.0
            a = a + ridge * self.total[:, None, None] * torch.diag(reg)[None]
            self.inv = torch.linalg.inv(a)  # (M, K, K)
        self.y00 = float(sh_basis(dirs[:1], 0)[0, 0])
        self.device = torch.device(device)
        self.dtype = torch.float64 if self.device.type == "cpu" else torch.float32
        for name in ("basis", "render_index", "pixel_basis", "sel", "texels", "flat", "w", "total", "inv"):
            if hasattr(self, name):
                t = getattr(self, name)
                setattr(self, name, t.to(self.device, self.dtype if t.is_floating_point() else t.dtype))

    def render(self, sh: SHTexture) -> torch.Tensor:
        """(N, C, H, W) views of an SH texture (nearest texels)."""
        k, c = sh.coeffs.shape[:2]
        flat = sh.coeffs.reshape(k, c, -1)[:, :, self.render_index]  # (K, C, P)
        basis = self.pixel_basis[:k].to(flat.dtype)  # (K, P)
        out = (flat * basis[:, None, :]).sum(0)
        n, h, w = self.shape
        return out.reshape(c, n, h, w).permute(1, 0, 2, 3)

    def fuse(self, images: torch.Tensor) -> SHTexture:
        """``(1 - alpha) * LSQ_order_N + alpha * LSQ_order_0`` of view images (N, C, H, W)."""
        n, c = images.shape[:2]
        dt, dev = self.dtype, self.device
        values = images.permute(1, 0, 2, 3).reshape(c, -1)[:, self.sel].to(dt) * self.w
        sums = torch.zeros(c, n * self.m, dtype=dt, device=dev).index_add_(1, self.flat, values)
        sums = sums.reshape(c, n, self.m)
        mean = sums.sum(1) / self.total  # (C, M) weighted mean of the views
        coeffs = torch.zeros(self.k, c, self.size * self.size, dtype=dt, device=dev)
        if self.k == 1:
            coeffs[0][:, self.texels] = mean / self.y00
        else:
            b = torch.einsum("cnm,nk->mkc", sums, self.basis)
            sol = torch.bmm(self.inv, b).permute(1, 2, 0)  # (K, C, M)
            sol = (1.0 - self.alpha) * sol
            sol[0] += self.alpha * mean / self.y00
            coeffs[:, :, self.texels] = sol
        weight = torch.zeros(self.size * self.size, dtype=dt, device=dev)
        weight[self.texels] = self.total
        k = self.k
        return SHTexture(
            coeffs.reshape(k, c, self.size, self.size).to(images.dtype),
            weight.reshape(self.size, self.size).to(images.dtype),
        )
