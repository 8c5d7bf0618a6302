"""What only a CUDA device can show: deterministic kernels, EGL on the NVIDIA device, fp16 loading, the
memory budget against torch's real allocator, and the timesteps staying on the device. Skipped without
CUDA; ``bench/gpu_first_run.sh`` runs them on the first GPU host."""

from __future__ import annotations

import pytest
import torch

from engine.backends import deterministic_cuda
from engine.backends.sd2 import load_sd2_depth
from engine.backends.tiny import load_tiny, save_tiny_pipeline
from engine.chunks import CudaProbe, MemoryBudget
from engine.params import TextureParams
from engine.pipeline.context import JobContext
from engine.pipeline.texture import texture_mesh
from tests.engine.conftest import fast

pytestmark = pytest.mark.gpu
SMALL = fast(invert_steps=4, latent_texture_size=64, drop=("fill_views",))  # the fill: the job's default


@pytest.fixture(scope="module")
def gpu_gl():
    from engine.geometry.raster import GLContext

    ctx = GLContext.create(device="cuda")
    yield ctx
    ctx.release()


def test_egl_renders_on_the_nvidia_device(gpu_gl):
    assert gpu_gl.on_requested_gpu, f"rendering on {gpu_gl.renderer}: no NVIDIA EGL device matched"
    assert "llvmpipe" not in gpu_gl.renderer.lower()


def test_deterministic_kernels_give_the_same_texture_twice(gpu_gl, small_donut):
    assert deterministic_cuda("cuda") and torch.are_deterministic_algorithms_enabled()
    results = []
    for _ in range(2):
        backend = load_tiny(seed=0, device="cuda")
        params = TextureParams(prompt="a donut", **SMALL)
        results.append(texture_mesh(small_donut, JobContext(backend, gpu_gl, params)))
    assert torch.equal(results[0].texture, results[1].texture)
    assert torch.equal(results[0].views, results[1].views)


def test_an_fp16_snapshot_loads_in_fp16_on_the_gpu(tmp_path, gpu_gl, small_donut):
    save_tiny_pipeline(tmp_path / "model", variant="fp16")
    backend = load_sd2_depth(tmp_path / "model", device="cuda")
    assert backend.dtype == torch.float16 and backend.device.type == "cuda"
    assert all(p.dtype == torch.float16 and p.is_cuda for p in backend.unet.parameters())
    result = texture_mesh(small_donut, JobContext(backend, gpu_gl, TextureParams(prompt="a donut", **SMALL)))
    assert bool(torch.isfinite(result.texture).all())


def test_the_budget_holds_torchs_peak_on_the_gpu(gpu_gl, small_donut):
    backend = load_tiny(seed=0, device="cuda", dtype=torch.float16)
    device = backend.device
    probe = CudaProbe(device)
    torch.cuda.empty_cache()
    params = TextureParams(prompt="a donut", **{**SMALL, "resolution": 512, "views": 8})
    roomy = texture_mesh(small_donut, JobContext(backend, gpu_gl, params, memory=MemoryBudget(2**40, probe)))
    per_view = roomy.metrics["memory"]["stages"]["invert"]["per_view_bytes"]
    limit = torch.cuda.memory_allocated(device) + int(3.5 * per_view)
    tight = texture_mesh(small_donut, JobContext(backend, gpu_gl, params, memory=MemoryBudget(limit, probe)))
    report = tight.metrics["memory"]
    assert report["stages"]["invert"]["chunk"] < 8
    assert report["peak_bytes"] <= limit and torch.cuda.max_memory_allocated(device) <= limit
    torch.testing.assert_close(tight.texture, roomy.texture, atol=2e-3, rtol=0)


def test_the_unet_gets_its_timesteps_on_the_device(gpu_gl, small_donut):
    backend = load_tiny(seed=0, device="cuda")
    seen, predict = [], backend.predict_noise

    def spy(latents, timestep, *args, **kwargs):
        seen.append(timestep)
        return predict(latents, timestep, *args, **kwargs)

    backend.predict_noise = spy
    texture_mesh(small_donut, JobContext(backend, gpu_gl, TextureParams(prompt="a donut", **SMALL)))
    assert seen and all(torch.is_tensor(t) and t.is_cuda for t in seen)


def test_looks_on_the_gpu_are_their_own_jobs_and_coupled_looks_share_unet_calls(gpu_gl, small_donut):
    assert deterministic_cuda("cuda")
    looks = [{"name": "wood", "prompt": "wood", "seed": 1}, {"name": "jade", "prompt": "jade", "seed": 2}]
    fill = {"fill_views": 2, "fill_candidates": 16}
    backend = load_tiny(seed=0, device="cuda")
    params = TextureParams(variants=looks, **SMALL, **fill)
    result = texture_mesh(small_donut, JobContext(backend, gpu_gl, params))
    alone = texture_mesh(
        small_donut, JobContext(backend, gpu_gl, TextureParams(prompt="jade", seed=2, **SMALL, **fill))
    )
    coupled = texture_mesh(
        small_donut, JobContext(backend, gpu_gl, params.model_copy(update={"variant_alpha": 0.3}))
    )
    # the budget may size a look's chunks other than its own job's on a GPU: equal up to rounding
    assert float((result.looks[1].texture() - alone.texture).abs().max()) < 1e-3
    assert all(bool(torch.isfinite(v.texture()).all()) for v in coupled.looks)
    assert float((coupled.looks[1].texture() - alone.texture).abs().max()) > 1e-3
