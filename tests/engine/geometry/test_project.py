"""Sampling, back-projection and SH least squares against the plain reference implementations."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from engine.geometry import reference
from engine.geometry.cameras import make_cameras
from engine.geometry.project import (
    BackProjection,
    backproject,
    render_sh,
    sample_texture,
    sh_basis,
    sh_lstsq,
    splat,
    taps,
    view_weights,
)


@pytest.fixture
def rng():
    return np.random.default_rng(7)


@pytest.mark.parametrize("mode", ["nearest", "bilinear"])
def test_sampling_matches_reference_including_wrapped_uvs(rng, mode):
    tex = rng.random((3, 8, 8))
    uv = rng.uniform(-0.7, 1.7, size=(2, 5, 6, 2))  # outside [0, 1] wraps
    ours = sample_texture(torch.from_numpy(tex), torch.from_numpy(uv), mode).numpy()
    np.testing.assert_allclose(ours, reference.sample_reference(tex, uv, mode), atol=1e-6)


def test_sampling_at_texel_centres_returns_texels(rng):
    tex = torch.from_numpy(rng.random((2, 4, 4)))
    cols, rows = np.meshgrid(np.arange(4), np.arange(4))
    uv = np.stack([(cols + 0.5) / 4, 1 - (rows + 0.5) / 4], -1)[None]
    out = sample_texture(tex, torch.from_numpy(uv), "bilinear")[0]
    torch.testing.assert_close(out, tex)


@pytest.mark.parametrize("mode", ["nearest", "bilinear"])
def test_backprojection_matches_reference(rng, mode):
    images = rng.random((3, 2, 6, 5))
    uv = rng.uniform(-0.2, 1.2, size=(3, 6, 5, 2))
    weights = rng.random((3, 6, 5)) * (rng.random((3, 6, 5)) > 0.3)
    bp = backproject(torch.from_numpy(images), torch.from_numpy(uv), torch.from_numpy(weights), 7, mode)
    value, weight = reference.backproject_reference(images, uv, weights, 7, mode)
    np.testing.assert_allclose(bp.value.numpy(), value, atol=1e-6)
    np.testing.assert_allclose(bp.weight.numpy(), weight, atol=1e-6)


def test_backprojection_is_the_adjoint_of_sampling(rng):
    tex = torch.from_numpy(rng.random((2, 9, 9)))
    uv = torch.from_numpy(rng.uniform(0, 1, size=(40, 2)))
    y = torch.from_numpy(rng.random((2, 40)))
    t = taps(uv, 9)
    sampled = sample_texture(tex, uv.view(1, 40, 1, 2)).reshape(2, 40)
    lhs = float((sampled * y).sum())
    rhs = float((tex.reshape(2, -1) * splat(y, t)).sum())
    assert lhs == pytest.approx(rhs, rel=1e-9)


def test_sampling_is_differentiable_in_the_texture(rng):
    tex = torch.from_numpy(rng.random((1, 6, 6))).requires_grad_(True)
    uv = torch.from_numpy(rng.uniform(0, 1, size=(1, 4, 4, 2)))
    sample_texture(tex, uv).sum().backward()
    expected = splat(torch.ones(1, 16, dtype=torch.float64), taps(uv, 6)).reshape(1, 6, 6)
    torch.testing.assert_close(tex.grad, expected)


def test_average_of_a_constant_is_that_constant(rng):
    images = torch.full((4, 3, 8, 8), 0.25)
    images[:, 1] = 0.75
    uv = torch.from_numpy(rng.uniform(0, 1, size=(4, 8, 8, 2)))
    weights = torch.from_numpy(rng.random((4, 8, 8)))
    avg = backproject(images, uv, weights, 16).average()
    seen = backproject(images, uv, weights, 16).seen
    assert torch.allclose(avg[0][seen], torch.tensor(0.25, dtype=avg.dtype))
    assert torch.allclose(avg[1][seen], torch.tensor(0.75, dtype=avg.dtype))
    assert isinstance(backproject(images, uv, weights, 16), BackProjection)


def test_view_weights_are_the_cosine_power_times_view_weight():
    normal = torch.tensor([[[[0.0, 0.0, 1.0], [0.0, 0.6, 0.8]]]])
    mask = torch.tensor([[[True, True]]])
    dirs = torch.tensor([[0.0, 0.0, 1.0]])
    w = view_weights(normal, mask, dirs, power=2.0, view_weight=[3.0])
    torch.testing.assert_close(w, torch.tensor([[[3.0, 3.0 * 0.64]]]))
    flipped = view_weights(-normal, mask, dirs)  # inconsistent winding still counts
    torch.testing.assert_close(flipped, torch.tensor([[[1.0, 0.8]]]))


def test_sh_basis_matches_reference_and_is_orthonormal():
    dirs = torch.from_numpy(np.random.default_rng(0).normal(size=(20000, 3)))
    dirs = dirs / dirs.norm(dim=1, keepdim=True)
    y = sh_basis(dirs, 2)
    for i in range(5):
        np.testing.assert_allclose(y[i].numpy(), reference.sh_basis_reference(dirs[i].numpy(), 2), atol=1e-12)
    gram = (y.T @ y) * (4 * math.pi / len(dirs))
    torch.testing.assert_close(gram, torch.eye(9, dtype=gram.dtype), atol=0.05, rtol=0)


def _views_of_known_sh(order: int, n_views: int = 9, size: int = 4, res: int = 8, seed: int = 1):
    """Views of a texture whose every texel holds known SH coefficients, seen by every view."""
    g = torch.Generator().manual_seed(seed)
    k = (order + 1) ** 2
    coeffs = torch.randn(k, 2, size, size, generator=g, dtype=torch.float64)
    dirs = torch.tensor([c.direction for c in make_cameras(n_views)], dtype=torch.float64)
    cols, rows = np.meshgrid(np.arange(res), np.arange(res))
    uv = torch.from_numpy(np.stack([(cols + 0.5) / res, 1 - (rows + 0.5) / res], -1)).expand(
        n_views, -1, -1, -1
    )
    basis = sh_basis(dirs, order)
    textures = torch.einsum("nk,kctu->nctu", basis, coeffs)
    images = torch.stack([sample_texture(textures[i], uv[i : i + 1], "nearest")[0] for i in range(n_views)])
    return coeffs, images, uv.contiguous(), dirs


@pytest.mark.parametrize("order", [0, 1, 2])
def test_sh_lstsq_recovers_known_coefficients(order):
    coeffs, images, uv, dirs = _views_of_known_sh(order)
    weights = torch.ones(images.shape[0], 8, 8, dtype=torch.float64)
    sh = sh_lstsq(images, uv, weights, dirs, 4, order, ridge=0.0)
    torch.testing.assert_close(sh.coeffs, coeffs, atol=1e-8, rtol=0)
    torch.testing.assert_close(render_sh(sh, uv, dirs), images, atol=1e-8, rtol=0)


def test_sh_lstsq_matches_reference_with_ridge(rng):
    images = rng.random((5, 2, 6, 6))
    uv = rng.uniform(0, 1, size=(5, 6, 6, 2))
    weights = rng.random((5, 6, 6))
    dirs = np.array([c.direction for c in make_cameras(5)])
    sh = sh_lstsq(*(torch.from_numpy(a) for a in (images, uv, weights, dirs)), 5, 1, ridge=0.1)
    ref = reference.sh_lstsq_reference(images, uv, weights, dirs, 5, 1, 0.1)
    np.testing.assert_allclose(sh.coeffs.numpy(), ref, atol=1e-9)


def test_order_one_lets_views_differ_where_order_zero_cannot():
    _coeffs, images, uv, dirs = _views_of_known_sh(1)
    w = torch.ones(images.shape[0], 8, 8, dtype=torch.float64)
    res0 = (render_sh(sh_lstsq(images, uv, w, dirs, 4, 0), uv, dirs) - images).abs().mean()
    res1 = (render_sh(sh_lstsq(images, uv, w, dirs, 4, 1, ridge=0.0), uv, dirs) - images).abs().mean()
    assert float(res1) < 1e-8 < float(res0) * 1e-3
    # order 0 gives every view the weighted mean of the views
    sh0 = sh_lstsq(images, uv, w, dirs, 4, 0)
    mean_view = images.mean(0)
    torch.testing.assert_close(render_sh(sh0, uv, dirs)[0], mean_view, atol=1e-9, rtol=0)


def test_texel_seen_by_one_view_falls_back_to_order_zero():
    images = torch.full((1, 1, 2, 2), 0.6, dtype=torch.float64)
    uv = torch.tensor([[[[0.25, 0.75], [0.75, 0.75]], [[0.25, 0.25], [0.75, 0.25]]]], dtype=torch.float64)
    w = torch.ones(1, 2, 2, dtype=torch.float64)
    dirs = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)
    sh = sh_lstsq(images, uv, w, dirs, 2, 1)
    other = torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64)
    # seen once: the same value from an unseen direction, not an extrapolation
    torch.testing.assert_close(render_sh(sh, uv, other), images, atol=1e-9, rtol=0)


@pytest.mark.parametrize("order", [0, 1, 2])
def test_projector_fast_path_equals_the_plain_ops(rng, order):
    from engine.geometry.project import SHProjector, SHTexture, sh_fuse

    images = torch.from_numpy(rng.random((6, 3, 10, 10)))
    uv = torch.from_numpy(rng.uniform(0, 1, size=(6, 10, 10, 2)))
    weights = torch.from_numpy(rng.random((6, 10, 10)) * (rng.random((6, 10, 10)) > 0.2))
    dirs = torch.tensor([c.direction for c in make_cameras(6)], dtype=torch.float64)
    proj = SHProjector(uv, weights, dirs, 9, order, 0.7)
    fast, plain = proj.fuse(images), sh_fuse(images, uv, weights, dirs, 9, order, 0.7)
    torch.testing.assert_close(fast.coeffs, plain.coeffs, atol=1e-9, rtol=1e-9)
    torch.testing.assert_close(fast.weight, plain.weight)
    sh = SHTexture(torch.from_numpy(rng.normal(size=((order + 1) ** 2, 3, 9, 9))), torch.ones(9, 9))
    torch.testing.assert_close(proj.render(sh), render_sh(sh, uv, dirs, "nearest"), atol=1e-9, rtol=1e-9)
