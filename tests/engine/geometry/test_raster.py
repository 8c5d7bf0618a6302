"""The EGL rasterizer: orientation, face-id exactness, depth, normals, positions, UV coverage."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from engine.errors import RenderContextError
from engine.geometry.cameras import camera_from_direction, make_cameras
from engine.geometry.raster import GLContext, rasterize, rasterize_uv
from engine.geometry.render import material_colors
from engine.io.samples import box_with_marker_faces


def test_front_view_of_a_quad_has_u_right_and_v_up(glctx):
    v = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], np.float32) * 0.5
    f = np.array([[0, 1, 2], [0, 2, 3]])
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float32)
    gb = rasterize(glctx, v, f, [camera_from_direction((0, 0, 1))], 64, uv=uv)
    m = gb.mask[0]
    rows, cols = torch.nonzero(m, as_tuple=True)
    u, vv = gb.uv[0][..., 0], gb.uv[0][..., 1]
    # along a row u grows to the right; down a column v shrinks (row 0 is the top)
    mid = int(rows.float().mean())
    assert torch.all(torch.diff(u[mid][m[mid]]) > 0)
    mc = int(cols.float().mean())
    assert torch.all(torch.diff(vv[:, mc][m[:, mc]]) < 0)
    np.testing.assert_allclose(gb.normal[0][m].numpy(), np.tile([0, 0, 1], (int(m.sum()), 1)), atol=1e-6)
    # positions lie on the quad and match the pixel grid
    pos = gb.position[0][m]
    assert float(pos[:, 2].abs().max()) < 1e-5
    np.testing.assert_allclose(pos[:, 0].numpy(), (u[m].numpy() - 0.5), atol=1e-4)
    assert float(gb.depth[0][m].mean()) == pytest.approx(2.0, abs=1e-4)
    assert set(gb.face_id[0][~m].unique().tolist()) == {-1}


def test_box_sides_and_their_markers_are_not_mirrored(glctx):
    mesh = box_with_marker_faces(64)
    cams = make_cameras(layout="list", angles=[(0, 0), (90, 0), (180, 0), (-90, 0)])
    gb = rasterize(glctx, mesh.normalized_vertices(), mesh.faces, cams, 96, uv=mesh.uv)
    colours = material_colors(mesh, gb, mode="nearest")
    # +Z face is blue, +X red, -Z yellow, -X cyan (see samples.box_with_marker_faces)
    expected = [(0.2, 0.2, 0.9), (0.9, 0.2, 0.2), (0.9, 0.9, 0.2), (0.2, 0.8, 0.8)]
    for i, rgb in enumerate(expected):
        m = gb.mask[i]
        rows, cols = torch.nonzero(m, as_tuple=True)
        centre = colours[i, :, int(rows.float().mean()), int(cols.float().mean())]
        np.testing.assert_allclose(centre.numpy(), rgb, atol=0.01)
        # the dark marker sits in the top-left quarter of the face as seen from outside
        dark = (colours[i].sum(0) < 0.3) & m
        dr, dc = torch.nonzero(dark, as_tuple=True)
        assert len(dr) > 0
        r0, r1, c0, c1 = rows.min(), rows.max(), cols.min(), cols.max()
        assert float(dr.float().mean()) < float(r0 + (r1 - r0) * 0.35)
        assert float(dc.float().mean()) < float(c0 + (c1 - c0) * 0.35)


def test_face_ids_are_exact(glctx):
    rng = np.random.default_rng(3)
    # a fan of thin triangles with random widths: each pixel centre must lie inside its face
    n = 60
    angles = np.sort(rng.uniform(0, 2 * np.pi, n))
    ring = np.stack([np.cos(angles), np.sin(angles), np.zeros(n)], 1) * 0.9
    v = np.concatenate([[[0, 0, 0]], ring]).astype(np.float32)
    f = np.array([[0, 1 + i, 1 + (i + 1) % n] for i in range(n)])
    res = 128
    cam = camera_from_direction((0, 0, 1), margin=0.0)
    gb = rasterize(glctx, v, f, [cam], res, uv=np.zeros((len(v), 2)))
    fid = gb.face_id[0].numpy()
    centres = (np.arange(res) + 0.5) / res * 2 - 1
    px, py = np.meshgrid(centres, -centres)
    tri = v[f][:, :, :2]
    checked = 0
    for r in range(0, res, 3):
        for c in range(0, res, 3):
            face = fid[r, c]
            if face < 0:
                continue
            a, b, cc = tri[face]
            p = np.array([px[r, c], py[r, c]])
            d = (b[1] - cc[1]) * (a[0] - cc[0]) + (cc[0] - b[0]) * (a[1] - cc[1])
            l1 = ((b[1] - cc[1]) * (p[0] - cc[0]) + (cc[0] - b[0]) * (p[1] - cc[1])) / d
            l2 = ((cc[1] - a[1]) * (p[0] - cc[0]) + (a[0] - cc[0]) * (p[1] - cc[1])) / d
            assert min(l1, l2, 1 - l1 - l2) > -1e-3, (r, c, face)
            checked += 1
    assert checked > 500


def test_nearer_surface_wins_and_has_smaller_depth(glctx):
    near = np.array([[-0.5, -0.5, 0.5], [0.5, -0.5, 0.5], [0.0, 0.5, 0.5]], np.float32)
    far = near.copy()
    far[:, 2] = -0.5
    v = np.concatenate([far, near])
    f = np.array([[0, 1, 2], [3, 4, 5]])
    gb = rasterize(glctx, v, f, [camera_from_direction((0, 0, 1))], 32)
    m = gb.mask[0]
    assert set(gb.face_id[0][m].tolist()) == {1}
    assert float(gb.depth[0][m].mean()) == pytest.approx(1.5, abs=1e-4)


def test_excluded_faces_are_not_drawn_but_keep_numbering(glctx):
    v = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], np.float32) * 0.5
    f = np.array([[0, 1, 2], [0, 2, 3]])
    gb = rasterize(glctx, v, f, [camera_from_direction((0, 0, 1))], 32, face_mask=np.array([False, True]))
    assert set(gb.face_id[0][gb.mask[0]].tolist()) == {1}


def test_many_views_in_one_call_and_resolution_check(glctx):
    v = np.array([[-1, -1, 0], [1, -1, 0], [0, 1, 0]], np.float32) * 0.5
    gb = rasterize(glctx, v, np.array([[0, 1, 2]]), make_cameras(8), 16)
    assert gb.mask.shape == (8, 16, 16) and gb.num_views == 8
    with pytest.raises(ValueError, match="resolution"):
        rasterize(glctx, v, np.array([[0, 1, 2]]), make_cameras(1), 0)


def test_uv_coverage_counts_overlaps(glctx):
    uv = np.array([[0.1, 0.1], [0.9, 0.1], [0.1, 0.9], [0.9, 0.9]])
    faces = np.array([[0, 1, 2], [0, 1, 2], [1, 3, 2]])
    cov = rasterize_uv(glctx, uv, faces, 32)
    assert float(cov.count.max()) == 2.0
    assert int(cov.mask.sum()) > 0.5 * 32 * 32
    # wrapping: the same triangle shifted by one tile covers the same texels
    shifted = rasterize_uv(glctx, uv + [1.0, -2.0], faces[:1], 32)
    same = rasterize_uv(glctx, uv, faces[:1], 32)
    assert torch.equal(shifted.mask, same.mask)


def test_missing_egl_names_the_packages():
    with pytest.raises(RenderContextError, match="libegl1"):
        GLContext.create(backend="no-such-backend")


def test_the_egl_device_follows_the_torch_device():
    from engine.geometry.raster import EGLDevice, egl_device_index

    mesa = EGLDevice(0, None, None, "EGL_MESA_device_software")
    gpus = [EGLDevice(1, 1, "/dev/dri/card1", "EGL_NV_device_cuda"), EGLDevice(2, 0, "/dev/dri/card0", "")]
    devices = [mesa, *gpus]
    assert egl_device_index("cuda:0", devices) == 2  # by the CUDA ordinal, not the EGL order
    assert egl_device_index("cuda:1", devices) == 1
    assert egl_device_index("cuda", devices) == 2
    assert egl_device_index("cuda:3", devices) is None  # no EGL device on that GPU: the caller warns
    assert egl_device_index("cpu", devices) == 0 and egl_device_index(None, devices) == 0
    with pytest.raises(ValueError, match="device"):
        egl_device_index("cuda:x", devices)


def test_a_context_asked_for_a_gpu_on_a_cpu_host_says_it_is_not_on_one(glctx):
    from engine.geometry.raster import GLContext, egl_devices

    devices = egl_devices()
    assert devices and all(d.cuda_device is None for d in devices)  # this host: Mesa only
    ctx = GLContext.create(device="cuda:0")
    try:
        assert ctx.software and not ctx.on_requested_gpu and ctx.device_index == 0
    finally:
        ctx.release()
    cpu = GLContext.create(device="cpu")
    try:
        assert cpu.on_requested_gpu  # nothing was asked of a GPU
        # several contexts in one process: each call renders with its own
        mesh = box_with_marker_faces()
        for ctx in (glctx, cpu, glctx):
            buf = rasterize(ctx, mesh.normalized_vertices(), mesh.faces, make_cameras(2), 32)
            assert int(buf.mask.sum()) > 100
    finally:
        cpu.release()
    buf = rasterize(glctx, mesh.normalized_vertices(), mesh.faces, make_cameras(2), 32)
    assert int(buf.mask.sum()) > 100


def test_stacked_faces_are_refused_before_a_pixel_is_drawn_and_draws_come_in_short_batches(glctx):
    """A layout (or a surface) of stacked copies of one big triangle: its pixel work is counted on
    the triangles first; what is drawn goes in batches, so a long draw never holds the GIL for long."""
    import time

    from engine.errors import MeshError
    from engine.geometry.raster import DRAW_FRAGMENTS, draw_batches, rasterize_uv

    uv = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    stacked = np.zeros((20_000, 3), np.int64) + np.array([0, 1, 2])
    start = time.perf_counter()
    with pytest.raises(MeshError) as info:
        rasterize_uv(glctx, uv, stacked, 512)
    assert info.value.code == "uv_overdraw" and time.perf_counter() - start < 1.0
    assert float(rasterize_uv(glctx, uv, stacked[:40], 512).count.max()) == 40  # within the cap: drawn
    runs = draw_batches(np.full(100, DRAW_FRAGMENTS / 10))
    assert sum(n for _, n in runs) == 100 and len(runs) >= 9 and runs[0][0] == 0
    assert all(a + n == b for (a, n), (b, _) in itertools.pairwise(runs))


def test_a_tiling_layout_is_drawn_not_refused(glctx):
    """UVs from 0 to 100 (a tiled texture): each big triangle is clipped to the square, once."""
    from engine.geometry.raster import rasterize_uv

    uv = np.array([[0.0, 0.0], [100.0, 0.0], [0.0, 100.0], [100.0, 100.0]])
    cov = rasterize_uv(glctx, uv, np.array([[0, 1, 2], [1, 3, 2]]), 64)
    assert float(cov.mask.float().mean()) > 0.9
