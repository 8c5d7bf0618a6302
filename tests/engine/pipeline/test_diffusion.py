"""The denoising loop's noise: the known pixels' blend keeps its variance, coupled looks share their
step noise (engine.pipeline.diffusion)."""

from __future__ import annotations

import pytest
import torch

from engine.backends.oracle import OracleBackend
from engine.geometry.cameras import make_cameras
from engine.geometry.project import SHProjector, view_weights
from engine.geometry.raster import rasterize
from engine.params import TextureParams
from engine.pipeline.context import JobContext
from engine.pipeline.diffusion import NoiseDraws, multiview_diffusion
from engine.pipeline.fill_plan import soft_mask
from engine.pipeline.types import KnownPixels, LatentViews


class FirstInput(Exception):
    """Raised by :class:`Recording` with the UNet's first input, to end the loop there."""

    def __init__(self, latents: torch.Tensor) -> None:
        self.latents = latents


class Recording(OracleBackend):
    def predict_noise(self, latents, timestep, embeds, depth, guidance_scale, views=None):
        raise FirstInput(latents.detach().clone())


def _first_input(glctx, donut, known: KnownPixels | None, params: TextureParams):
    cams = make_cameras(2, "ring")
    buf = rasterize(glctx, donut.normalized_vertices(), donut.faces, cams, 64, uv=donut.uv)
    w = view_weights(buf.normal, buf.mask, buf.view_dirs)
    depth = torch.zeros(2, 1, 64, 64)
    with pytest.raises(FirstInput) as got:
        multiview_diffusion(
            JobContext(Recording(donut), glctx, params), LatentViews(cams, buf, w, depth, 128), known=known
        )
    return got.value.latents, buf


def test_the_known_pixels_blend_keeps_unit_noise_across_its_band(glctx, donut):
    """At the first step the views are noise: where a soft mask blends the known pixels' noised latents
    into them, the blend's std stays 1 (two independent noises would give 0.71 where m is 0.5)."""
    params = TextureParams(prompt="x", steps=50, resolution=64, sh_order=0)
    x_free, buf = _first_input(glctx, donut, None, params)
    half = torch.zeros_like(buf.mask)
    half[..., :32] = True  # the left half of each view is known
    cams_mask = soft_mask(half & buf.mask, radius=4.0, within=buf.mask)  # (2, 1, 64, 64)
    latents = torch.rand(2, 3, 64, 64)
    x, _ = _first_input(glctx, donut, KnownPixels(latents, cams_mask), params)
    band = (cams_mask[:, 0] > 0.2) & (cams_mask[:, 0] < 0.8) & buf.mask
    assert int(band.sum()) > 200
    std = float(x.permute(1, 0, 2, 3)[:, band].std())
    assert 0.95 <= std <= 1.05, std
    # the noise the known pixels were taken to is the views' own: off the mask they are unchanged
    off = (cams_mask[:, 0] == 0) & buf.mask
    torch.testing.assert_close(x.permute(1, 0, 2, 3)[:, off], x_free.permute(1, 0, 2, 3)[:, off])


def test_coupled_looks_share_their_step_noise_and_independent_ones_do_not(glctx, donut):
    """DDIM's step noise with eta > 0: the looks of a job with variant_alpha > 0 get one draw (their
    joint update would average independent draws down to a std of 1/sqrt(L)); independent looks each
    draw their own, from their own seed."""
    cams = make_cameras(2, "ring")
    buf = rasterize(glctx, donut.normalized_vertices(), donut.faces, cams, 32, uv=donut.uv)
    w = view_weights(buf.normal, buf.mask, buf.view_dirs)
    render = SHProjector(buf.uv, w, buf.view_dirs, 64, 0, 0.5).render
    mask = buf.mask[:, None]
    draw = NoiseDraws(4, 64, 0, torch.device("cpu"))

    def gens():
        return [torch.Generator().manual_seed(s) for s in (1, 2, 3)]

    shared = draw.variance(gens(), mask, render, 2, 32, shared=True).reshape(3, 2, 4, 32, 32)
    own = draw.variance(gens(), mask, render, 2, 32, shared=False).reshape(3, 2, 4, 32, 32)
    torch.testing.assert_close(shared[1], shared[0])
    torch.testing.assert_close(shared[2], shared[0])
    torch.testing.assert_close(own[0], shared[0])  # the first look's draw either way
    assert not torch.allclose(own[1], own[0])
    assert float(shared.mean(0).std()) == pytest.approx(1.0, abs=0.05)
    assert float(own.mean(0).std()) == pytest.approx(3**-0.5, abs=0.05)
