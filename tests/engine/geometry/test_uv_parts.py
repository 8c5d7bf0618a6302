"""xatlas over independent parts (engine.geometry.uv: split_parts and xatlas_atlas's parts): each part its own
xatlas mesh, charted on xatlas's threads at once and packed into one atlas, the result in the input's
order."""

from __future__ import annotations

import numpy as np
import trimesh

from engine.geometry.uv import split_parts, uv_quality, xatlas_atlas
from engine.geometry.uv_estimate import estimate_xatlas
from engine.geometry.uv_project import project_unwrap


def _spheres(n: int, level: int = 3) -> tuple[np.ndarray, np.ndarray]:
    verts, faces = [], []
    for i in range(n):
        s = trimesh.creation.icosphere(subdivisions=level)
        v = s.vertices * 0.3 + [i * 0.8 - 0.4 * (n - 1), 0, 0]
        v = v + np.random.default_rng(i).normal(size=v.shape) * 1e-4
        faces.append(s.faces + sum(len(x) for x in verts))
        verts.append(v)
    return np.concatenate(verts), np.concatenate(faces).astype(np.int64)


def _same_corners(v, f, vm, f_out) -> bool:
    return np.allclose(v[f], v[vm][f_out])


def test_parts_are_charted_apart_and_packed_together_in_the_input_order(glctx):
    v, f = _spheres(3)
    parts = split_parts(f, None)
    assert sorted(len(p) for p in parts) == [len(f) // 3] * 3
    # shuffle the faces: the result must follow the input's order, not the parts'
    order = np.random.default_rng(0).permutation(len(f))
    f = f[order]
    parts = split_parts(f, None)
    vm, f_out, uv, attempts, charts = xatlas_atlas(v, f, 512, 60.0, 0, parts=parts)
    assert attempts == 1 and charts >= 3 and f_out.shape == f.shape
    assert _same_corners(v, f, vm, f_out)
    util, overlap = uv_quality(glctx, uv, f_out)
    assert util > 0.4 and overlap < 1e-3, (util, overlap)
    # one packed atlas: the three equal spheres get equal shares of it
    areas = []
    for p in parts:
        t = uv[f_out[p]]
        e1, e2 = t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
        a = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]).sum()
        areas.append(a)
    assert max(areas) / min(areas) < 1.1, areas


def test_a_big_single_part_is_cut_along_the_projection_charts():
    s = trimesh.creation.icosphere(subdivisions=6)  # 81,920 faces, one part
    f = np.asarray(s.faces, np.int64)
    chart = project_unwrap(s.vertices, f, resolution=512).chart
    parts = split_parts(f, chart, cluster_faces=12_000)
    assert len(parts) > 1 and sum(len(p) for p in parts) == len(f)
    assert len(np.unique(np.concatenate(parts))) == len(f)
    # a small part is left whole
    assert len(split_parts(f[:1000], chart[:1000], cluster_faces=12_000)) == 1
    # the estimate of the cut mesh spreads over the threads
    one = estimate_xatlas(s.vertices, f, threads=2)
    cut = estimate_xatlas(s.vertices, f, parts=[len(p) for p in parts], threads=2)
    assert cut.predicted_s < one.predicted_s and cut.parts == len(parts)
