"""Alg. 1, consistent 2D diffusion, with ``tiny``."""

from __future__ import annotations

import pytest
import torch

from engine.pipeline.images import ImagesParams, center_crop_mask, consistent_images, independent_images

PROMPTS = ("a jungle", "an angel", "gears")


def _initial(params: ImagesParams, mask: torch.Tensor, c: int = 4) -> torch.Tensor:
    """The initial latents Alg. 1 draws (same generator order as consistent_images)."""
    h = params.resolution // 8
    m = torch.nn.functional.interpolate(mask[None, None].float(), size=(h, h), mode="nearest")[0, 0].bool()
    gen = torch.Generator().manual_seed(params.seed)
    shared = torch.randn(1, c, h, h, generator=gen)
    independent = torch.randn(len(params.prompts), c, h, h, generator=gen)
    return torch.where(m, shared, independent)


def test_alpha_one_is_independent_generation_from_the_same_noise(tiny):
    params = ImagesParams(prompts=PROMPTS, alpha=1.0, steps=4, resolution=128, seed=3)
    mask = center_crop_mask(128, 64)
    _, latents = consistent_images(tiny, params, mask, return_latents=True)
    alone = independent_images(tiny, params, _initial(params, mask))
    torch.testing.assert_close(latents, alone, atol=1e-4, rtol=1e-4)


def test_alpha_zero_makes_the_masked_region_identical(tiny):
    params = ImagesParams(prompts=PROMPTS, alpha=0.0, steps=4, resolution=128, seed=3)
    mask = center_crop_mask(128, 64)
    images, latents = consistent_images(tiny, params, mask, return_latents=True)
    m = center_crop_mask(16, 8)
    inside = latents[:, :, m]
    assert torch.equal(inside[0], inside[1]) and torch.equal(inside[1], inside[2])
    assert not torch.allclose(latents[0][:, ~m], latents[1][:, ~m])  # outside, each image its own
    # decoded: the inner part of the masked region agrees far better than the outside
    inner = center_crop_mask(128, 32)
    spread_in = images[:, :, inner].std(0).mean()
    spread_out = images[:, :, ~center_crop_mask(128, 80)].std(0).mean()
    assert float(spread_in) < 0.5 * float(spread_out)


@pytest.mark.slow  # >= 10 s: the full tier
def test_intermediate_alpha_lies_between(tiny):
    mask = center_crop_mask(128, 64)
    m = center_crop_mask(16, 8)

    def masked_spread(alpha):
        params = ImagesParams(prompts=PROMPTS, alpha=alpha, steps=4, resolution=128, seed=3)
        _, lat = consistent_images(tiny, params, mask, return_latents=True)
        return float(lat[:, :, m].std(0).mean())

    assert masked_spread(0.0) < masked_spread(0.97) < masked_spread(1.0) + 1e-6


def test_bad_parameters(tiny):
    with pytest.raises(ValueError, match="alpha"):
        consistent_images(
            tiny, ImagesParams(prompts=PROMPTS, alpha=1.5, resolution=128), center_crop_mask(128, 8)
        )
    with pytest.raises(ValueError, match="mask"):
        consistent_images(tiny, ImagesParams(prompts=PROMPTS, resolution=128), center_crop_mask(64, 8))
    with pytest.raises(ValueError, match="center_crop"):
        center_crop_mask(128, 0)
