"""The bake's normal equations over the texels the view pixels touch (not the whole T x T texture).

A T x T fit has T*T unknowns, but only the texels that some pixel's bilinear taps reach take part in
the data term; at 4096² and 8 views of 512² that is a few percent of them. The system is assembled
over those A texels only, from per-cell moments of the points accumulated a chunk of views at a time,
so its memory and time follow the points and the texels they reach, not T². The smoothness term
couples two touched texels that are 4-neighbours (not across the texture's border): the others are
filled afterwards by push-pull, as before. :func:`engine.geometry.reference.fit_texture_cg` is the
plain gather/splat solve of the same system over the whole texture.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass

import torch

from engine.geometry.project import texel_coords

# the 3 x 3 neighbour offsets (row, col) of a texel, in the order of each row's 9 entries
OFFSETS = tuple((dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1))
CENTRE = OFFSETS.index((0, 0))
CORNERS = ((0, 0), (0, 1), (1, 0), (1, 1))  # (dy, dx) of a cell's corners, as :func:`taps` orders them
PAIR = ((0, 1), (1, 2))  # moment index of the x (or y) weights' product of corners a, b in {0, 1}
SECOND, FIRST = 9, 4  # per cell: 9 second moments, then 4 corner weights, then 4 x C weighted values


@dataclass(frozen=True)
class SeenSystem:
    """The fit's normal equations ``(S^T W S + lam L) x = S^T W I`` restricted to A touched texels.

    texels: (A,) int64 flat ids (row * T + col), sorted. values: (A, 9) float32 and cols: (A, 9)
    int32 (half the memory traffic of int64 in the sparse product): each row's 9 entries at
    :data:`OFFSETS`, as compact indices, a row's own where the neighbour is missing (its value is 0).
    rhs: (A, C) float32. weight: (A,) float32 the splatted weight sum.
    lam: the smoothness weight.
    """

    size: int
    texels: torch.Tensor
    values: torch.Tensor
    cols: torch.Tensor
    rhs: torch.Tensor
    weight: torch.Tensor
    lam: float

    def csr(self) -> torch.Tensor:
        """The matrix as an (A, A) sparse CSR tensor."""
        a = len(self.texels)
        crow = torch.arange(0, 9 * a + 1, 9, device=self.values.device, dtype=torch.int32)
        with warnings.catch_warnings():  # CSR is "beta" in torch's words; products on it are plain kernels
            warnings.simplefilter("ignore", UserWarning)
            return torch.sparse_csr_tensor(crow, self.cols.reshape(-1), self.values.reshape(-1), (a, a))

    def gather_product(self, z: torch.Tensor) -> torch.Tensor:
        """``matrix @ z`` for z (A, C) by a gather over the 9 entries of each row (no sparse library:
        the same sums in the same order on every run, for deterministic CUDA)."""
        near = torch.index_select(z, 0, self.cols.reshape(-1)).reshape(*self.cols.shape, z.shape[1])
        return torch.einsum("an,anc->ac", self.values, near)


def cell_moments(
    images: torch.Tensor,
    uv: torch.Tensor,
    weights: torch.Tensor,
    size: int,
    view_chunk: int,
    progress: Callable[[], None] | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per texel cell that holds a weighted pixel: its flat id (K,) int64, sorted, and its moments
    (K, 13 + 4C): the 9 products of the x and y corner weights, the 4 corner weights and the 4 x C
    corner-weighted values, each summed over its pixels times their weight. Views (N, C, H, W), uv
    (N, H, W, 2), weights (N, H, W), ``view_chunk`` views at a time (the points of a chunk are its
    only per-pixel memory)."""
    c = images.shape[1]
    ids = torch.zeros(0, dtype=torch.long, device=images.device)
    moments = torch.zeros(0, SECOND + FIRST * (1 + c), device=images.device)
    for a in range(0, len(images), view_chunk):
        sel = weights[a : a + view_chunk] > 0
        values = images[a : a + view_chunk].permute(1, 0, 2, 3)[:, sel].float()  # (C, P)
        pw = weights[a : a + view_chunk][sel].float()
        x, y = texel_coords(uv[a : a + view_chunk][sel], size)
        x0, y0 = torch.floor(x), torch.floor(y)
        fx, fy = (x - x0).float(), (y - y0).float()
        cell = y0.long().remainder(size) * size + x0.long().remainder(size)
        del x, y, x0, y0
        wx, wy = (1 - fx, fx), (1 - fy, fy)
        qx = (wx[0] * wx[0], wx[0] * wx[1], wx[1] * wx[1])
        qy = (wy[0] * wy[0], wy[0] * wy[1], wy[1] * wy[1])
        corner = [pw * wx[dx] * wy[dy] for dy, dx in CORNERS]
        cols = [pw * qx[i] * qy[j] for i in range(3) for j in range(3)] + corner
        cols += [values[k] * w for w in corner for k in range(c)]
        feats = torch.stack(cols, 1)
        del cols, corner, values, qx, qy, wx, wy, fx, fy
        ids, moments = merge_cells(torch.cat([ids, cell]), torch.cat([moments, feats]))
        if progress is not None:
            progress()
    return ids, moments


def merge_cells(ids: torch.Tensor, rows: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Sum the rows (K, M) that share a cell id (K,): (unique ids sorted, their sums)."""
    unique, inverse = torch.unique(ids, sorted=True, return_inverse=True)
    summed = torch.zeros(len(unique), rows.shape[1], dtype=rows.dtype, device=rows.device)
    return unique, summed.index_add_(0, inverse, rows)


def seen_system(
    images: torch.Tensor,
    uv: torch.Tensor,
    weights: torch.Tensor,
    size: int,
    smoothness: float,
    view_chunk: int,
    progress: Callable[[], None] | None = None,
) -> SeenSystem:
    """Assemble the fit's normal equations over the texels the pixels touch (see the module)."""
    c = images.shape[1]
    cells, m = cell_moments(images, uv, weights, size, view_chunk, progress)
    device = m.device
    r, col = cells // size, cells % size
    corner_ids = [((r + dy) % size) * size + (col + dx) % size for dy, dx in CORNERS]
    texels = torch.unique(torch.cat(corner_ids), sorted=True)
    a = len(texels)
    compact = [torch.searchsorted(texels, ids) for ids in corner_ids]
    del corner_ids
    weight = torch.zeros(a, device=device)
    rhs = torch.zeros(a, c, device=device)
    values = torch.zeros(a * 9, device=device)
    for k, (dy, dx) in enumerate(CORNERS):
        weight.index_add_(0, compact[k], m[:, SECOND + k])
        rhs.index_add_(0, compact[k], m[:, SECOND + FIRST + k * c : SECOND + FIRST + (k + 1) * c])
        for ey, ex in CORNERS:
            moment = m[:, PAIR[dx][ex] * 3 + PAIR[dy][ey]]
            values.index_add_(0, compact[k] * 9 + OFFSETS.index((ey - dy, ex - dx)), moment)
    del m, compact
    values = values.reshape(a, 9)
    cols, found = neighbours(texels, size)
    observed = weight > 1e-6
    lam = smoothness * float(weight[observed].mean()) if bool(observed.any()) else 0.0
    if lam:
        tr, tc = texels // size, texels % size
        inside = {(-1, 0): tr > 0, (1, 0): tr < size - 1, (0, -1): tc > 0, (0, 1): tc < size - 1}
        for o, ok in inside.items():  # a 4-neighbour outside the touched set adds no smoothness term
            edge = (ok & found[:, OFFSETS.index(o)]).float() * lam
            values[:, OFFSETS.index(o)] -= edge
            values[:, CENTRE] += edge
    return SeenSystem(size, texels, values, cols, rhs, weight, lam)


def neighbours(texels: torch.Tensor, size: int) -> tuple[torch.Tensor, torch.Tensor]:
    """For sorted flat texel ids (A,): each one's 9 neighbours at :data:`OFFSETS` (wrapping) as compact
    indices (A, 9) int32, a texel's own index where the neighbour is not among them, and whether it is."""
    a = len(texels)
    r, c = texels // size, texels % size
    cols = torch.empty(a, 9, dtype=torch.int32, device=texels.device)
    found = torch.empty(a, 9, dtype=torch.bool, device=texels.device)
    own = torch.arange(a, device=texels.device, dtype=torch.int32)
    for k, (dy, dx) in enumerate(OFFSETS):
        want = ((r + dy) % size) * size + (c + dx) % size
        at = torch.searchsorted(texels, want, out_int32=True).clamp_max(a - 1)
        hit = texels[at] == want
        cols[:, k], found[:, k] = torch.where(hit, at, own), hit
    return cols, found
