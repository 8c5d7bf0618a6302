"""The SD2-depth architecture (random weights) through whole jobs on the CPU: at its full widths in
float32, and scaled down ("smoke", the same layout and the same casts) in half precision.

No GPU has run the real model's shapes; this is where shape mistakes that only the real widths expose,
and 16-bit/32-bit mismatches at the modules' boundaries, show up first. A CUDA worker runs fp16; this CPU
runs bfloat16, the same half-precision boundaries with another exponent range. The two are checked
apart because a CPU without bfloat16 instructions (AVX2 only, as CI's) emulates them: the full widths in
bfloat16 took 930 s for the texture job and 213 s for the images job there, against seconds in float32
(docs/testing.md). The GPU tier (``tests/engine/test_cuda.py``) runs the full widths in fp16.
"""

from __future__ import annotations

import pytest
import torch

from engine.backends.tiny import sd2_depth_architecture
from engine.io.samples import torus
from engine.params import ImagesParams, TextureParams
from engine.pipeline.context import JobContext
from engine.pipeline.images import center_crop_mask, consistent_images
from engine.pipeline.texture import texture_mesh

pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("full_size")]  # one worker builds each model once
HALF = torch.bfloat16


class Boundaries:
    """The dtypes of the tensors that enter and leave the UNet, the VAE decoder and the text encoder."""

    def __init__(self, backend) -> None:
        self.seen: dict[str, set[tuple[str, str]]] = {}
        for name, module in (
            ("unet", backend.unet),
            ("decoder", backend.vae.decoder),
            ("text_encoder", backend.text_encoder),
        ):
            module.register_forward_hook(self._hook(name), with_kwargs=True)

    def _hook(self, name: str):
        def hook(module, args, kwargs, output):
            tensors = [a for a in (*args, *kwargs.values()) if torch.is_tensor(a) and a.is_floating_point()]
            out = output[0] if isinstance(output, tuple) else getattr(output, "sample", None)
            if out is None:
                out = getattr(output, "last_hidden_state", output)
            self.seen.setdefault(name, set()).update(
                {("in", str(t.dtype)) for t in tensors} | {("out", str(out.dtype))}
            )

        return hook


@pytest.fixture(scope="module")
def full():
    """The full widths in float32."""
    return sd2_depth_architecture("full", seed=0, dtype=torch.float32)


@pytest.fixture(scope="module")
def smoke_half():
    """The same layout, scaled down, in half precision."""
    return sd2_depth_architecture("smoke", seed=0, dtype=HALF)


@pytest.fixture(params=["full", "smoke_half"])
def model(request):
    """Each of the two: (backend, its dtype)."""
    backend, _ = request.getfixturevalue(request.param)
    return backend, torch.float32 if request.param == "full" else HALF


def test_the_architecture_is_sd2_depths(full):
    backend, counts = full
    assert counts["unet"] == 865_913_604 and backend.unet.config.in_channels == 5
    assert counts["vae"] == 83_653_863 and backend.latent_channels == 4 and backend.vae_scale_factor == 8
    text = backend.text_encoder.config
    assert text.num_hidden_layers == 23 and text.hidden_size == 1024
    assert backend.resolution_multiple == 64 and backend.prediction_type == "epsilon"
    assert all(p.dtype == torch.float32 for p in backend.unet.parameters())


def test_the_smoke_model_is_cast_whole_to_half_precision(smoke_half):
    backend, _ = smoke_half
    for module in (backend.unet, backend.vae, backend.text_encoder):
        assert all(p.dtype == HALF for p in module.parameters())


def test_a_whole_texture_job_runs(model, glctx):
    backend, dtype = model
    seen = Boundaries(backend)
    mesh = torus(segments=24, rings=12, texture_size=64)
    params = TextureParams(
        prompt="a glazed ceramic donut",
        resolution=64,
        views=2,
        steps=1,
        invert_steps=1,
        invert_tol=0.0,
        texture_size=512,
        invert_texture_size=64,
        latent_texture_size=32,
    )
    result = texture_mesh(mesh, JobContext(backend, glctx, params))
    assert result.texture.dtype == torch.float32 and bool(torch.isfinite(result.texture).all())
    assert result.views.shape == (2, 3, 64, 64) and bool(torch.isfinite(result.views).all())
    assert result.metrics["inversion"]["steps_run"] == 1
    assert all(torch.isfinite(torch.tensor(float(result.metrics[k]))) for k in ("cross_view_spread", "seam"))
    # every module took and gave its dtype (the backend casts at its boundary, returns float32)
    for name in ("unet", "decoder"):
        assert seen.seen[name] == {("in", str(dtype)), ("out", str(dtype))}, (name, seen.seen[name])
    assert seen.seen["text_encoder"] == {("out", str(dtype))}  # it takes token ids
    assert result.backend["dtype"] == str(dtype).removeprefix("torch.")
    assert result.metrics["memory"]["stages"]["invert"]["chunk"] >= 1


def test_a_whole_images_job_runs(model):
    backend, _ = model
    params = ImagesParams(prompts=("a red brick wall", "a mossy brick wall"), steps=1, resolution=64)
    images = consistent_images(backend, params, center_crop_mask(64, 32))
    assert images.shape == (2, 3, 64, 64) and images.dtype == torch.float32
    assert bool(torch.isfinite(images).all()) and 0.0 <= float(images.min()) <= float(images.max()) <= 1.0
