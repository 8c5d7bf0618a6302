"""A fast projection unwrap for meshes xatlas would not finish in the time budget (dense scans).

Charts are made on a smoothed copy of the surface (so that a scan's noise does not shatter them).
Faces are grouped by the axis (±X, ±Y, ±Z) of their smoothed normal, each group split into connected
charts, and every chart projected on its axis plane: a face goes to an axis it faces (positive raw
normal component), so no triangle flips. Charts of a few faces are merged into a neighbouring chart
they face as well. The charts are rotated to their principal axes and packed on a skyline, with padding.
Every step is a sort, a scatter or an array pass: O(F log F) in the face count.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

AXES = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], np.float64)
# the two in-plane axes of each projection, chosen so that the projected triangles keep their winding
PLANES = (((0, 0, -1), (0, 1, 0)), ((0, 0, 1), (0, 1, 0)), ((1, 0, 0), (0, 0, -1)),
          ((1, 0, 0), (0, 0, 1)), ((1, 0, 0), (0, 1, 0)), ((-1, 0, 0), (0, 1, 0)))  # fmt: skip


@dataclass(frozen=True)
class ProjectionUnwrap:
    """A packed projection atlas.

    vmapping: (V',) int64 input vertex of each output vertex. faces: (F, 3) int64 into the output
    vertices, the input's face order. uvs: (V', 2) float64 in [0, 1]. charts: number of charts.
    chart: (F,) int64 chart of each face.
    """

    vmapping: np.ndarray
    faces: np.ndarray
    uvs: np.ndarray
    charts: int
    chart: np.ndarray


def face_adjacency(faces: np.ndarray) -> np.ndarray:
    """(E, 2) pairs of faces that share an edge (each manifold edge once; a non-manifold edge pairs its
    faces in order), by one sort of the edge keys."""
    f = np.asarray(faces, np.int64)
    edges = np.sort(f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    owner = np.repeat(np.arange(len(f)), 3)
    key = edges[:, 0] * (int(edges.max(initial=0)) + 1) + edges[:, 1]
    order = np.argsort(key, kind="stable")
    ks, os_ = key[order], owner[order]
    same = ks[1:] == ks[:-1]
    return np.stack([os_[:-1][same], os_[1:][same]], 1)


def connected_labels(n: int, pairs: np.ndarray) -> np.ndarray:
    """(n,) component label (its smallest member) of each node under the undirected ``pairs``: min-label
    hooking with pointer jumping, a few array passes."""
    labels = np.arange(n)
    if not len(pairs):
        return labels
    a, b = pairs[:, 0], pairs[:, 1]
    while True:
        la, lb = labels[a], labels[b]
        low = np.minimum(la, lb)
        changed = la != lb
        if not changed.any():
            break
        # hook the larger root onto the smaller one, then jump pointers until each points at a root
        np.minimum.at(labels, np.maximum(la, lb)[changed], low[changed])
        while True:
            nxt = labels[labels]
            if np.array_equal(nxt, labels):
                break
            labels = nxt
    return labels


def smoothed_positions(vertices: np.ndarray, faces: np.ndarray, rounds: int = 8) -> np.ndarray:
    """Vertices moved halfway to the mean of their neighbours ``rounds`` times (Laplacian smoothing):
    the charts are cut and projected on this copy, so a scan's noise flips no projected triangle. The
    mesh keeps its own positions; only its UVs come from here."""
    corners = faces.reshape(-1)
    nbr = faces[:, [1, 2, 0, 2, 0, 1]].reshape(-1, 2)  # the two other corners of each corner's face
    count = np.bincount(corners, minlength=len(vertices)).astype(np.float64) * 2
    count = np.maximum(count, 1)[:, None]
    v = vertices.copy()
    for _ in range(rounds):
        ring = v[nbr].sum(1)  # (3F, 3)
        mean = np.stack([np.bincount(corners, ring[:, k], minlength=len(v)) for k in range(3)], 1) / count
        v = 0.5 * v + 0.5 * mean
    return v


def _smoothed_normals(vertices: np.ndarray, faces: np.ndarray, rounds: int = 3) -> np.ndarray:
    """Face normals averaged with their vertices' neighbourhoods ``rounds`` times (noise-robust)."""
    tri = vertices[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # area-weighted
    corners = faces.reshape(-1)
    for _ in range(rounds):
        spread = np.repeat(fn, 3, axis=0)
        vn = np.stack([np.bincount(corners, spread[:, k], minlength=len(vertices)) for k in range(3)], 1)
        fn = vn[faces].sum(1)
    return fn / np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-30)


def _charts(vertices: np.ndarray, faces: np.ndarray, min_faces: int) -> tuple[np.ndarray, np.ndarray]:
    """(F,) axis and (F,) chart of each face."""
    tri = vertices[faces]
    raw = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    raw_dots = raw @ AXES.T  # (F, 6), > 0: the face faces that axis
    smooth = _smoothed_normals(vertices, faces) @ AXES.T
    # the smoothed normal's axis, among those the face itself faces; else the raw normal's own axis
    axis = np.where(raw_dots > 0, smooth, -np.inf).argmax(1)
    none = ~(raw_dots > 0).any(1)  # degenerate faces: any axis
    axis[none] = smooth[none].argmax(1)
    adj = face_adjacency(faces)
    for _ in range(3):  # merge small charts into a neighbour they also face
        same = axis[adj[:, 0]] == axis[adj[:, 1]]
        labels = connected_labels(len(faces), adj[same])
        size = np.bincount(labels, minlength=len(faces))[labels]
        small = size < min_faces
        if not small.any():
            break
        moved = False
        for a, b in ((adj[:, 0], adj[:, 1]), (adj[:, 1], adj[:, 0])):
            # a small-chart face takes the axis of a neighbour in a bigger chart that it also faces
            take = small[a] & ~small[b] & (raw_dots[a, axis[b]] > 0) & (axis[a] != axis[b])
            if take.any():
                axis[a[take]] = axis[b[take]]
                small[a[take]] = False
                moved = True
        if not moved:
            break
    same = axis[adj[:, 0]] == axis[adj[:, 1]]
    labels = connected_labels(len(faces), adj[same])
    _, chart = np.unique(labels, return_inverse=True)
    return axis, chart.reshape(-1)


def _split_sparse_charts(
    corners: np.ndarray,
    chart: np.ndarray,
    min_fill: float,
    min_faces: int,
    rounds: int = 8,
    max_share: float = 1 / 8,
) -> np.ndarray:
    """Split charts that fill less than ``min_fill`` of their bounding box (an L, a ring, limbs) in two at
    the median face along the box's longer side, round after round: each half is a subset of a flat
    projection, so it cannot overlap itself. corners: (F, 3, 2) projected corners of each face."""
    lo_c, hi_c = corners.min(1), corners.max(1)
    e1, e2 = corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]
    area = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    cent = corners.mean(1)
    for _ in range(rounds):
        n = int(chart.max()) + 1
        lo = np.full((n, 2), np.inf)
        hi = np.full((n, 2), -np.inf)
        np.minimum.at(lo, chart, lo_c)
        np.maximum.at(hi, chart, hi_c)
        size = hi - lo
        box = np.maximum(size[:, 0] * size[:, 1], 1e-30)
        fill = np.bincount(chart, area, minlength=n) / box
        count = np.bincount(chart, minlength=n)
        # sparse charts, and charts so big that shelves of them would leave wide gaps
        split = ((fill < min_fill) | (box > max_share * box.sum())) & (count >= 2 * min_faces)
        if not split.any():
            break
        faces = np.flatnonzero(split[chart])
        c = chart[faces]
        long_axis = (size[c, 1] > size[c, 0]).astype(np.int64)
        key = cent[faces, long_axis]
        order = np.lexsort((key, c))
        cs = c[order]
        start = np.r_[0, np.flatnonzero(cs[1:] != cs[:-1]) + 1]
        first = np.repeat(start, np.diff(np.r_[start, len(cs)]))
        rank = np.arange(len(cs)) - first
        upper = rank >= count[cs] // 2
        new_id = np.full(n, -1)
        new_id[np.flatnonzero(split)] = n + np.arange(int(split.sum()))
        chart = chart.copy()
        moved = faces[order][upper]
        chart[moved] = new_id[chart[moved]]
    _, chart = np.unique(chart, return_inverse=True)
    return chart.reshape(-1)


def _skyline_pack(
    w: np.ndarray, h: np.ndarray, pad: float, cells: int = 512
) -> tuple[np.ndarray, np.ndarray, float]:
    """Offsets (x, y) of rectangles w x h (padded by ``pad`` on each side), tallest first, each at the
    lowest place of a skyline of ``cells`` columns (leftmost on ties), in the smallest square (3 %
    steps) that holds them; returns (x, y, side used)."""
    from numpy.lib.stride_tricks import sliding_window_view

    order = np.argsort(-h, kind="stable")
    pw, ph = w + 2 * pad, h + 2 * pad
    side = max(float(np.sqrt((pw * ph).sum())), float(pw.max()))
    while True:
        unit = side / cells
        span = np.clip(np.ceil(pw / unit).astype(np.int64), 1, cells)
        sky = np.zeros(cells)
        x = np.zeros(len(w))
        y = np.zeros(len(w))
        for i in order:
            k = int(span[i])
            tops = sliding_window_view(sky, k).max(1)
            at = int(tops.argmin())
            x[i], y[i] = at * unit + pad, tops[at] + pad
            sky[at : at + k] = tops[at] + ph[i]
        height = float(sky.max())
        if height <= side:
            used = np.flatnonzero(sky > 0)
            width = (used[-1] + 1) * unit if len(used) else side
            return x, y, max(float(width), height)
        side *= 1.03


def project_unwrap(
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    resolution: int = 1024,
    padding_px: float = 2.0,
    min_faces: int = 24,
    min_fill: float = 0.55,
) -> ProjectionUnwrap:
    """Unwrap by axis projection: see the module docstring. ``resolution`` sets the padding in texels."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    if not len(f):
        raise ValueError("faces must not be empty")
    planes = np.array(PLANES, np.float64)  # (6, 2, 3)
    v = smoothed_positions(v, f)
    axis, chart = _charts(v, f, min_faces)
    corners = np.einsum("fcj,fkj->fck", v[f], planes[axis])
    chart = _split_sparse_charts(corners, chart, min_fill, min_faces)
    n_charts = int(chart.max()) + 1
    # output vertices: one per (chart, input vertex) corner
    corner_chart = np.repeat(chart, 3)
    key = corner_chart * len(v) + f.reshape(-1)
    uniq, inverse = np.unique(key, return_inverse=True)
    vmapping = uniq % len(v)
    vchart = uniq // len(v)
    out_faces = inverse.reshape(-1, 3)
    # project each output vertex on its chart's axis plane
    chart_axis = np.zeros(n_charts, np.int64)
    chart_axis[chart] = axis
    uv = np.einsum("vj,vkj->vk", v[vmapping], planes[chart_axis[vchart]])
    # rotate each chart to its principal axes (a tighter box), then move it to its corner at 0
    mean = np.zeros((n_charts, 2))
    np.add.at(mean, vchart, uv)
    mean /= np.maximum(np.bincount(vchart, minlength=n_charts), 1)[:, None]
    d = uv - mean[vchart]
    cov = np.zeros((n_charts, 3))
    np.add.at(cov, vchart, np.stack([d[:, 0] ** 2, d[:, 1] ** 2, d[:, 0] * d[:, 1]], 1))
    theta = 0.5 * np.arctan2(2 * cov[:, 2], cov[:, 0] - cov[:, 1])
    c, s = np.cos(theta)[vchart], np.sin(theta)[vchart]
    uv = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], 1)
    lo = np.full((n_charts, 2), np.inf)
    hi = np.full((n_charts, 2), -np.inf)
    np.minimum.at(lo, vchart, uv)
    np.maximum.at(hi, vchart, uv)
    tall = (hi - lo)[:, 1] > (hi - lo)[:, 0]  # shelves hold wide boxes best: turn tall ones
    turn = tall[vchart]
    uv[turn] = np.stack([uv[turn, 1], -uv[turn, 0]], 1)
    lo[tall], hi[tall] = np.stack([lo[tall, 1], -hi[tall, 0]], 1), np.stack([hi[tall, 1], -lo[tall, 0]], 1)
    uv -= lo[vchart]
    size = hi - lo
    # pack with the padding in texels: two passes (the first finds the scale)
    pad = 0.0
    for _ in range(2):
        x, y, side = _skyline_pack(size[:, 0], size[:, 1], pad)
        pad = padding_px * side / resolution
    x, y, side = _skyline_pack(size[:, 0], size[:, 1], pad)
    uv = (uv + np.stack([x, y], 1)[vchart]) / side
    return ProjectionUnwrap(vmapping, out_faces, np.clip(uv, 0.0, 1.0), n_charts, chart)
