"""Backends: the depth convention, guidance, the VAE, the offline SD2-depth loader, the oracle."""

from __future__ import annotations

import copy
import json
import os

import pytest
import torch

from engine.backends import depth_condition
from engine.backends.loading import load_backend
from engine.backends.oracle import OracleBackend, OracleOptions
from engine.backends.sd2 import ModelNotFoundError, load_sd2_depth
from engine.backends.tiny import save_tiny_pipeline
from engine.io.samples import torus
from engine.params import SCHEDULERS


def test_depth_condition_near_is_high_and_background_is_minus_one():
    depth = torch.zeros(1, 16, 16)
    mask = torch.zeros(1, 16, 16, dtype=torch.bool)
    mask[0, 4:12, 4:12] = True
    depth[0, 4:12, 4:8] = 1.5  # nearer half
    depth[0, 4:12, 8:12] = 2.5  # farther half
    cond = depth_condition(depth, mask, 16)[0, 0]
    assert float(cond[0, 0]) == pytest.approx(-1.0, abs=1e-5)  # background is the farthest
    assert float(cond[8, 5]) > float(cond[8, 10]) > -1.0  # nearer pixel gets the larger value
    assert float(cond.max()) == pytest.approx(1.0, abs=1e-5)
    assert depth_condition(depth, mask, 8).shape == (1, 1, 8, 8)


def test_tiny_backend_shapes_and_differentiable_decode(tiny):
    emb = tiny.encode_prompts(["a red chair, front view", "a red chair, back view"], ["", ""])
    assert emb.shape == (4, 77, 32)
    lat = torch.randn(2, 4, 16, 16, generator=torch.Generator().manual_seed(0))
    out = tiny.predict_noise(lat, 500, emb, torch.zeros(2, 1, 16, 16), 7.5)
    assert out.shape == lat.shape and torch.isfinite(out).all()
    x = lat.clone().requires_grad_(True)
    img = tiny.decode(x)
    assert img.shape == (2, 3, 128, 128) and float(img.min()) >= 0 and float(img.max()) <= 1
    img.mean().backward()
    assert float(x.grad.abs().sum()) > 0
    assert tiny.encode(img.detach()).shape == lat.shape
    assert tiny.vae_scale_factor == 8 and tiny.latent_channels == 4


def test_classifier_free_guidance_is_uncond_plus_scale_times_difference(tiny):
    emb = tiny.encode_prompts(["a cat"], ["blurry"])
    lat = torch.randn(1, 4, 8, 8, generator=torch.Generator().manual_seed(1))
    depth = torch.rand(1, 1, 8, 8) * 2 - 1
    guided = tiny.predict_noise(lat, 300, emb, depth, 5.0)
    with torch.no_grad():
        uncond = tiny.unet(torch.cat([lat, depth], 1), 300, encoder_hidden_states=emb[:1]).sample
        cond = tiny.unet(torch.cat([lat, depth], 1), 300, encoder_hidden_states=emb[1:]).sample
    torch.testing.assert_close(guided, uncond + 5.0 * (cond - uncond), atol=1e-5, rtol=1e-4)
    # the depth really conditions the model
    other = tiny.predict_noise(lat, 300, emb, -depth, 5.0)
    assert not torch.allclose(guided, other)


def test_sd2_loader_reads_a_saved_pipeline_offline(tmp_path, tiny, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    folder = save_tiny_pipeline(tmp_path / "sd2", seed=0, prediction_type="v_prediction")
    vae_cfg = folder / "vae" / "config.json"
    cfg = json.loads(vae_cfg.read_text())
    cfg["scaling_factor"] = 0.3
    vae_cfg.write_text(json.dumps(cfg))
    backend = load_sd2_depth(folder)
    assert backend.prediction_type == "v_prediction"  # read from the config, not assumed
    assert backend.scaling_factor == pytest.approx(0.3)
    assert len(backend.weights_hash()) == 64
    # same weights as the in-code tiny model: the same prediction
    emb = backend.encode_prompts(["a vase"], [""])
    lat = torch.randn(1, 4, 8, 8, generator=torch.Generator().manual_seed(2))
    a = backend.predict_noise(lat, 400, emb, torch.zeros(1, 1, 8, 8), 3.0)
    b = tiny.predict_noise(lat, 400, tiny.encode_prompts(["a vase"], [""]), torch.zeros(1, 1, 8, 8), 3.0)
    torch.testing.assert_close(a, b)
    monkeypatch.setenv("MESHTEX_MODEL_PATH", str(folder))
    assert load_backend("sd2-depth").model_id == str(folder)


def test_missing_weights_say_where_they_were_looked_for(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "hf"))
    monkeypatch.delenv("MESHTEX_MODEL_PATH", raising=False)
    with pytest.raises(ModelNotFoundError) as err:
        load_sd2_depth(tmp_path / "nowhere")
    assert str(tmp_path / "nowhere") in err.value.message and "never downloaded" in err.value.message
    assert err.value.code == "model_not_found"
    partial = tmp_path / "partial"
    (partial / "vae").mkdir(parents=True)
    (partial / "model_index.json").write_text("{}")
    with pytest.raises(ModelNotFoundError, match="missing unet"):
        load_sd2_depth(partial)
    with pytest.raises(ModelNotFoundError, match="stable-diffusion-2-depth"):
        load_backend("sd2-depth")


def test_oracle_predicts_the_noise_that_leads_to_its_reference(glctx):
    from engine.backends.base import ViewSet
    from engine.geometry.cameras import make_cameras

    oracle = OracleBackend(torus(segments=16, rings=8, texture_size=32))
    oracle.prepare(ViewSet(make_cameras(2), 16, glctx))
    x0 = oracle._targets
    eps = torch.randn(x0.shape, generator=torch.Generator().manual_seed(0))
    t = 601
    abar = oracle.scheduler.alphas_cumprod[t]
    xt = abar.sqrt() * x0 + (1 - abar).sqrt() * eps
    torch.testing.assert_close(oracle.predict_noise(xt, t, None, None, 7.5), eps, atol=1e-5, rtol=1e-5)
    img = torch.rand(1, 3, 8, 8)
    torch.testing.assert_close(oracle.decode(oracle.encode(img)), img)
    with pytest.raises(ValueError, match="color_shift"):
        OracleBackend(oracle.reference, OracleOptions(color_shift=2.0))


def test_unknown_model_and_scheduler_are_clear_errors():
    with pytest.raises(ValueError, match="model must be one of"):
        load_backend("sd3")
    with pytest.raises(ValueError, match="scheduler must be one of"):
        load_backend("tiny", scheduler="lms")


def test_an_fp16_only_snapshot_loads_in_fp16_straight_from_its_variant_files(tmp_path, tiny, monkeypatch):
    import diffusers
    import transformers

    from engine.backends.sd2 import weights_variant

    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    folder = save_tiny_pipeline(tmp_path / "fp16", seed=0, variant="fp16")
    names = {f.name for f in (folder / "unet").iterdir()}
    assert any(".fp16." in n for n in names)
    assert not any(n.endswith(".safetensors") and ".fp16." not in n for n in names)
    assert weights_variant(folder / "unet", torch.float16) == "fp16"
    assert weights_variant(folder / "vae", torch.float32) == "fp16"  # the only weights there

    calls = []
    for cls in (diffusers.UNet2DConditionModel, diffusers.AutoencoderKL, transformers.CLIPTextModel):
        original = cls.from_pretrained.__func__

        def spy(klass, *args, _original=original, **kwargs):
            calls.append((klass.__name__, kwargs))
            return _original(klass, *args, **kwargs)

        monkeypatch.setattr(cls, "from_pretrained", classmethod(spy))
    half = load_sd2_depth(folder, dtype=torch.float16)
    assert half.dtype == torch.float16
    assert all(next(m.parameters()).dtype == torch.float16 for m in (half.unet, half.vae, half.text_encoder))
    # every weight file is read as fp16 in fp16: no float32 model is built first and cast
    assert {name for name, _ in calls} == {"UNet2DConditionModel", "AutoencoderKL", "CLIPTextModel"}
    for name, kwargs in calls:
        assert kwargs["variant"] == "fp16"
        assert kwargs.get("torch_dtype", kwargs.get("dtype")) == torch.float16, name
    full = load_sd2_depth(folder)  # the CPU default, float32, upcast from the fp16 files
    assert full.dtype == torch.float32 and next(full.unet.parameters()).dtype == torch.float32
    emb = full.encode_prompts(["a vase"], [""])
    lat = torch.randn(1, 4, 8, 8, generator=torch.Generator().manual_seed(2))
    a = full.predict_noise(lat, 400, emb, torch.zeros(1, 1, 8, 8), 3.0)
    b = tiny.predict_noise(lat, 400, tiny.encode_prompts(["a vase"], [""]), torch.zeros(1, 1, 8, 8), 3.0)
    torch.testing.assert_close(a, b, atol=2e-2, rtol=2e-2)  # the same model, rounded to fp16


def test_a_snapshot_with_both_variants_loads_the_full_precision_files_on_cpu(tmp_path):
    from engine.backends.sd2 import weights_variant

    folder = save_tiny_pipeline(tmp_path / "both", seed=0)
    save_tiny_pipeline(folder, seed=0, variant="fp16")
    assert weights_variant(folder / "unet", torch.float32) is None
    assert weights_variant(folder / "unet", torch.float16) == "fp16"
    # a snapshot whose UNet alone has the fp16 variant: each component loads what it has
    for f in (folder / "vae").glob("*.fp16.*"):
        f.unlink()
    assert weights_variant(folder / "vae", torch.float16) is None
    half = load_sd2_depth(folder, dtype=torch.float16)
    assert next(half.vae.parameters()).dtype == torch.float16


def test_images_use_a_text_to_image_model_when_there_is_one(tmp_path, monkeypatch):
    from engine.backends.loading import load_images_backend
    from engine.backends.sd2 import load_sd2_t2i

    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "hf"))
    monkeypatch.delenv("MESHTEX_T2I_MODEL_PATH", raising=False)
    depth = save_tiny_pipeline(tmp_path / "depth", seed=0)
    t2i = save_tiny_pipeline(tmp_path / "t2i", seed=1, depth=False)

    backend, warnings = load_images_backend("sd2-depth", model_path=depth, t2i_model_path=t2i)
    assert warnings == [] and backend.name == "sd2-t2i" and not backend.depth_conditioned
    assert backend.unet.config.in_channels == 4 and backend.model_id == str(t2i)
    monkeypatch.setenv("MESHTEX_T2I_MODEL_PATH", str(t2i))
    assert load_sd2_t2i().model_id == str(t2i)
    monkeypatch.delenv("MESHTEX_T2I_MODEL_PATH")

    # without one: sd2-depth, with a warning that says why and where it looked
    backend, warnings = load_images_backend("sd2-depth", model_path=depth)
    assert backend.name == "sd2-depth" and backend.depth_conditioned
    assert len(warnings) == 1 and "flat depth map" in warnings[0]
    assert "stable-diffusion-2-1-base" in warnings[0]
    tiny_t2i, warnings = load_images_backend("tiny")
    assert not tiny_t2i.depth_conditioned and warnings == []
    with pytest.raises(ValueError, match="oracle"):
        load_images_backend("oracle:x.glb")


def test_a_depth_loader_refuses_a_text_to_image_snapshot(tmp_path):
    from engine.errors import EngineError

    t2i = save_tiny_pipeline(tmp_path / "t2i", seed=1, depth=False)
    with pytest.raises(EngineError, match="4 channels"):
        load_sd2_depth(t2i)


def test_attention_runs_through_pytorch_sdpa(tiny):
    # diffusers' AttnProcessor2_0 is torch.nn.functional.scaled_dot_product_attention; no xformers
    assert tiny.describe()["attention"] == ["AttnProcessor2_0"]


def test_cuda_processes_ask_for_deterministic_kernels(monkeypatch):
    from engine.backends import deterministic_cuda

    monkeypatch.delenv("CUBLAS_WORKSPACE_CONFIG", raising=False)
    assert deterministic_cuda("cpu") is False and not torch.are_deterministic_algorithms_enabled()
    try:
        assert deterministic_cuda("cuda:1") is True
        assert torch.are_deterministic_algorithms_enabled()
        assert torch.is_deterministic_algorithms_warn_only_enabled()
        assert os.environ["CUBLAS_WORKSPACE_CONFIG"] == ":4096:8"
    finally:
        torch.use_deterministic_algorithms(False)


@pytest.mark.parametrize("name", SCHEDULERS)
def test_every_scheduler_steps_from_the_sample_it_is_given(name):
    """The pipeline hands ``step()`` the fused latents rendered from the texture, not what the
    scheduler returned last time. A sampler that rebuilds the sample from its own history (UniPC's
    corrector, from ``last_sample``) would discard the fusion: its output would not follow the input."""
    from engine.backends.schedulers import make_scheduler, sd2_ddim

    scheduler = make_scheduler(name, sd2_ddim().config)
    scheduler.set_timesteps(10)
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(1, 4, 8, 8, generator=gen) * float(scheduler.init_noise_sigma)
    for i, t in enumerate(scheduler.timesteps[:6]):
        eps = torch.randn(1, 4, 8, 8, generator=gen)
        if i >= 2:  # the history (model outputs, last sample) is there from step 1 on
            fused = x + 0.1 * torch.randn(1, 4, 8, 8, generator=gen)  # as the fusion moves it
            twin = copy.deepcopy(scheduler)
            out_fused = twin.step(eps, t, fused).prev_sample
            out = copy.deepcopy(scheduler).step(eps, t, x).prev_sample
            # a step scales its sample by sigma_prev / sigma_t in the data-preserving form (DDIM:
            # sqrt(a_prev / a_t) >= 1; Euler: 1), so the output moves at least as much as the input;
            # UniPC with its corrector moves 0.63-0.92 of it here
            moved = float((out_fused - out).norm() / (fused - x).norm())
            assert moved > 0.97, f"{name} at step {i}: output moved {moved:.3f} of its input's change"
        x = scheduler.step(eps, t, x).prev_sample


def test_ddim_never_clips_whatever_the_snapshot_says():
    from engine.backends.schedulers import make_scheduler, sd2_ddim

    config = {**sd2_ddim().config, "clip_sample": True, "thresholding": True}
    scheduler = make_scheduler("ddim", config)
    assert scheduler.config.clip_sample is False and scheduler.config.thresholding is False
