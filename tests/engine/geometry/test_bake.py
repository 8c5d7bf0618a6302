"""Fitting a texture to views, filling unseen texels and dilating gutters."""

from __future__ import annotations

import numpy as np
import torch

from engine.geometry.bake import FitOptions, dilate_gutters, fit_texture, push_pull_fill
from engine.geometry.cameras import make_cameras
from engine.geometry.project import psnr, sample_texture, view_weights
from engine.geometry.raster import rasterize, rasterize_uv
from engine.geometry.render import image_to_tensor
from engine.io.samples import torus


def test_fit_reproduces_the_views_of_a_known_texture(glctx):
    mesh = torus(segments=48, rings=24, texture_size=128)
    truth = image_to_tensor(mesh.materials[0].image)
    cams = make_cameras(8)
    gb = rasterize(glctx, mesh.normalized_vertices(), mesh.faces, cams, 128, uv=mesh.uv)
    views = sample_texture(truth, gb.uv) * gb.mask[:, None]
    w = view_weights(gb.normal, gb.mask, gb.view_dirs)
    charts = rasterize_uv(glctx, mesh.uv, mesh.faces, 128).mask
    baked = fit_texture(views, gb.uv, w, 128, chart_mask=charts, options=FitOptions(iterations=40))
    again = sample_texture(baked.texture, gb.uv)
    assert psnr(again, views, gb.mask) >= 35.0
    # where the views saw the surface the texture is the truth
    seen = baked.observed
    assert psnr(baked.texture[:, seen], truth[:, seen]) >= 30.0
    assert baked.texture.shape == (3, 128, 128) and baked.residual < 0.1


def test_push_pull_fills_holes_from_known_texels():
    tex = torch.zeros(3, 16, 16)
    known = torch.zeros(16, 16, dtype=torch.bool)
    known[2:6, 2:6] = True
    tex[:, known] = torch.tensor([0.2, 0.4, 0.6])[:, None]
    filled = push_pull_fill(tex, known)
    torch.testing.assert_close(filled, torch.tensor([0.2, 0.4, 0.6])[:, None, None].expand(3, 16, 16))
    # known texels never change
    tex2 = torch.rand(3, 16, 16)
    assert torch.equal(push_pull_fill(tex2, known)[:, known], tex2[:, known])


def test_dilation_extends_chart_colours_into_gutters():
    tex = torch.zeros(1, 12, 12)
    chart = torch.zeros(12, 12, dtype=torch.bool)
    chart[4:8, 4:8] = True
    tex[0, 4:8, 4:8] = 0.8
    tex[0, ~chart] = 0.1  # what a fill left there
    out = dilate_gutters(tex, chart, pixels=2)
    assert torch.allclose(out[0, 2:10, 2:10], torch.tensor(0.8))
    assert float(out[0, 0, 0]) == np.float32(0.1)  # beyond the dilation radius: untouched


def _case(glctx, size: int = 96):
    mesh = torus(segments=40, rings=20, texture_size=size)
    truth = image_to_tensor(mesh.materials[0].image)
    cams = make_cameras(6)
    gb = rasterize(glctx, mesh.normalized_vertices(), mesh.faces, cams, 96, uv=mesh.uv)
    views = sample_texture(truth, gb.uv) * gb.mask[:, None]
    w = view_weights(gb.normal, gb.mask, gb.view_dirs)
    charts = rasterize_uv(glctx, mesh.uv, mesh.faces, size).mask
    return views, gb, w, charts


def test_the_seen_system_is_the_gather_splat_operator_over_the_touched_texels():
    from engine.geometry.bake_system import seen_system
    from engine.geometry.project import gather, splat, taps
    from engine.geometry.reference import laplacian_within

    rng = torch.Generator().manual_seed(0)
    size = 17  # odd, so that wrapping at the borders shows
    puv = torch.rand(1, 1, 500, 2, generator=rng) * 1.4 - 0.2  # some points outside [0, 1]: wrapped
    pw = torch.rand(1, 1, 500, generator=rng) + 0.01
    image = torch.rand(1, 3, 1, 500, generator=rng)
    z = torch.rand(3, size, size, generator=rng)
    # two chunks of views: the moments of each are merged
    system = seen_system(torch.cat([image, image]), torch.cat([puv, puv]), torch.cat([pw, pw]), size, 0.3, 1)
    t = taps(puv.reshape(-1, 2), size)
    touched = torch.zeros(size * size, dtype=torch.bool)
    touched[t.index.reshape(-1)] = True
    assert torch.equal(system.texels, torch.nonzero(touched)[:, 0])
    assert len(system.texels) < size * size  # not every texel: the system is smaller than the texture
    touched = touched.reshape(size, size)
    p2 = torch.cat([pw.reshape(-1)] * 2)
    t2 = taps(torch.cat([puv.reshape(-1, 2)] * 2), size)
    want = splat(gather(z, t2) * p2, t2).reshape(3, size, size) + system.lam * laplacian_within(z, touched)
    want = want.reshape(3, -1)[:, system.texels].T
    zs = z.reshape(3, -1)[:, system.texels].T.contiguous()
    torch.testing.assert_close(system.csr() @ zs, want, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(system.gather_product(zs), want, rtol=1e-5, atol=1e-5)
    values = torch.cat([image.reshape(3, -1)] * 2, 1)
    rhs = splat(values * p2, t2)[:, system.texels].T
    torch.testing.assert_close(system.rhs, rhs, rtol=1e-5, atol=1e-5)


def test_the_fill_and_the_dilation_in_bands_are_the_one_pass():
    from engine.geometry.bake import dilate_in_place, fill_in_place
    from engine.geometry.reference import dilate_gutters_conv

    rng = torch.Generator().manual_seed(1)
    for size in (37, 64):  # odd: the pyramid's padding; even
        tex = torch.rand(3, size, size, generator=rng)
        known = torch.rand(size, size, generator=rng) > 0.9
        whole = fill_in_place(tex.clone(), known)
        for rows in (2, 6, 16):
            torch.testing.assert_close(fill_in_place(tex.clone(), known, rows), whole, rtol=0, atol=1e-6)
        chart = torch.rand(size, size, generator=rng) > 0.7
        chart[: size // 2] = False  # a wide gutter above: its rings are thin (the sparse path)
        whole = dilate_in_place(tex.clone(), chart, 4)
        torch.testing.assert_close(whole, dilate_gutters_conv(tex, chart, 4), rtol=0, atol=1e-6)
        for rows in (2, 6, 16):
            torch.testing.assert_close(dilate_in_place(tex.clone(), chart, 4, rows), whole, rtol=0, atol=1e-6)


def test_a_bake_under_a_small_room_is_the_same_bake_in_chunks(glctx):
    views, gb, w, charts = _case(glctx)
    whole = fit_texture(views, gb.uv, w, 96, chart_mask=charts)
    steps: list[tuple[int, int]] = []
    small = fit_texture(
        views, gb.uv, w, 96, chart_mask=charts, room=400_000, progress=lambda d, t: steps.append((d, t))
    )
    assert small.view_chunk < len(views) and small.row_chunk < 96  # it did split the work
    torch.testing.assert_close(small.texture, whole.texture, rtol=0, atol=1e-4)
    assert torch.equal(small.observed, whole.observed)
    # progress within the stage: steps that only go forward, ending at the total
    done = [d for d, _ in steps]
    assert len(steps) > 10 and done == sorted(done) and steps[-1][0] == steps[-1][1]


def test_the_preconditioned_fit_matches_plain_cg(glctx):
    from engine.geometry.reference import fit_texture_cg

    views, gb, w, charts = _case(glctx)
    # both solved to convergence: the same minimizer
    fast = fit_texture(views, gb.uv, w, 96, chart_mask=charts, options=FitOptions(iterations=2000, tol=1e-9))
    slow = fit_texture_cg(views, gb.uv, w, 96, chart_mask=charts, iterations=2000)
    torch.testing.assert_close(fast.texture, slow.texture, rtol=0, atol=2e-3)
    assert torch.equal(fast.observed, slow.observed)
    # at the defaults (a tolerance against 60 plain iterations) they agree where the views saw
    quick = fit_texture(views, gb.uv, w, 96, chart_mask=charts)
    before = fit_texture_cg(views, gb.uv, w, 96, chart_mask=charts)
    diff = (quick.texture - before.texture).abs()[:, charts]
    assert float(diff.mean()) < 2e-3 and float(diff.max()) < 0.1
    assert quick.residual <= 5e-6
    assert psnr(sample_texture(quick.texture, gb.uv), views, gb.mask) >= 35.0


def test_the_fit_without_sparse_products_is_the_same_fit(glctx, monkeypatch):
    # deterministic CUDA hosts apply the normal operator by gather and splat instead of a sparse product
    views, gb, w, charts = _case(glctx)
    sparse = fit_texture(views, gb.uv, w, 96, chart_mask=charts)
    monkeypatch.setattr("engine.geometry.bake.sparse_products_ok", lambda device: False)
    dense = fit_texture(views, gb.uv, w, 96, chart_mask=charts)
    torch.testing.assert_close(dense.texture, sparse.texture, rtol=0, atol=1e-4)
