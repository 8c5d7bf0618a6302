"""View chunks: batched work over views in chunks gives the unchunked result, never takes more views at
once than its chunk, halves on CUDA out-of-memory, and plans decoder checkpointing when memory is short."""

from __future__ import annotations

import pytest
import torch

from engine import chunks
from engine.backends.oracle import OracleBackend
from engine.backends.sd2 import load_tiny
from engine.chunks import Chunker, auto_chunk, resolve_chunk, slices
from engine.samples import torus
from engine.texture import TextureParams, inversion_plan, texture_mesh

FAST = {
    "steps": 3,
    "resolution": 64,
    "texture_size": 512,
    "views": 4,
    "invert_steps": 6,
    "invert_texture_size": 64,
    "latent_texture_size": 32,
}


class Spy:
    """Records the batch sizes a backend's decode and noise prediction see (and whether the decoder
    was checkpointed), without changing what they return."""

    def __init__(self, backend) -> None:
        self.decode_sizes: list[int] = []
        self.grad_decode_sizes: list[int] = []
        self.unet_sizes: list[int] = []
        self.checkpointed: list[bool] = []
        decode, predict = backend.decode, backend.predict_noise

        def spy_decode(latents, views=None):
            self.decode_sizes.append(latents.shape[0])
            if torch.is_grad_enabled():
                self.grad_decode_sizes.append(latents.shape[0])
            self.checkpointed.append(backend.checkpointing and torch.is_grad_enabled())
            return decode(latents, views=views)

        def spy_predict(latents, *args, **kwargs):
            self.unet_sizes.append(latents.shape[0])
            return predict(latents, *args, **kwargs)

        backend.decode, backend.predict_noise = spy_decode, spy_predict


@pytest.fixture(scope="module")
def donut():
    return torus(segments=24, rings=12, texture_size=64)


def _run(glctx, backend, mesh, **extra):
    return texture_mesh(mesh, TextureParams(prompt="a donut", **FAST, **extra), backend=backend, glctx=glctx)


def test_one_view_at_a_time_gives_the_all_views_result_with_tiny(glctx, donut):
    whole, one = load_tiny(seed=0), load_tiny(seed=0)
    spy_whole, spy_one = Spy(whole), Spy(one)
    a = _run(glctx, whole, donut, view_chunk=4)
    b = _run(glctx, one, donut, view_chunk=1)
    assert max(spy_whole.decode_sizes) == 4 and max(spy_whole.unet_sizes) == 4
    assert max(spy_one.decode_sizes) == 1 and max(spy_one.unet_sizes) == 1
    assert a.metrics["inversion"]["steps_run"] == b.metrics["inversion"]["steps_run"] == 6
    assert b.metrics["inversion"]["view_chunk"] == 1
    # the UNet and the decoder round differently at batch 1 and 4 (~1e-6), and the inversion's Adam
    # steps are sign-like where a residual is near 0: the same result up to that float noise
    assert b.metrics["inversion"]["loss_last"] == pytest.approx(a.metrics["inversion"]["loss_last"], rel=1e-3)
    assert b.metrics["cross_view_spread"] == pytest.approx(a.metrics["cross_view_spread"], rel=1e-2)
    for x, y in ((a.views, b.views), (a.texture, b.texture)):
        diff = (x - y).abs()
        assert float(diff.mean()) < 1e-4 and float(diff.max()) < 2e-2


def _inversion_inputs(glctx, donut):
    """tiny, the texels of 4 views at 64², random latents and their decodes."""
    from engine.cameras import make_cameras
    from engine.project import view_weights
    from engine.raster import rasterize
    from engine.texture import ViewTexels, decode_views

    tiny = load_tiny(seed=0)
    buf = rasterize(glctx, donut.normalized_vertices(), donut.faces, make_cameras(4), 64, uv=donut.uv)
    texels = ViewTexels(buf.uv, view_weights(buf.normal, buf.mask, buf.view_dirs), 64, torch.device("cpu"))
    latents = torch.randn(4, 4, 8, 8, generator=torch.Generator().manual_seed(0))
    return tiny, texels, latents, decode_views(tiny, latents, Chunker(4, 4, torch.device("cpu")))


def test_inversion_in_chunks_of_one_view_equals_all_views_at_once(glctx, donut):
    from engine.texture import gan_inversion

    tiny, texels, latents, initial = _inversion_inputs(glctx, donut)
    out = {}
    for chunk in (4, 2, 1):
        params = TextureParams(prompt="x", **{**FAST, "invert_steps": 20}, view_chunk=chunk)
        out[chunk] = gan_inversion(tiny, latents, texels, params, lambda *a: None, None, initial=initial)
        assert out[chunk][1]["view_chunk"] == chunk
    torch.testing.assert_close(out[2][0], out[4][0], atol=1e-5, rtol=0)
    diff = (out[1][0] - out[4][0]).abs()
    assert float(diff.mean()) < 1e-3 and float(diff.max()) < 1e-2  # float noise, see above
    assert out[1][1]["loss_last"] == pytest.approx(out[4][1]["loss_last"], rel=1e-3)
    assert out[4][1]["loss_last"] < 0.8 * out[4][1]["loss_first"]


def test_chunks_keep_each_views_identity_with_the_oracle(glctx, donut):
    """The oracle's decoder shifts each view's colours its own way: a chunk must know its views."""
    runs = {}
    for chunk in (4, 3, 1):
        backend = OracleBackend(donut, color_shift=0.08, perturb="decoder")
        runs[chunk] = _run(glctx, backend, donut, view_chunk=chunk)
    for chunk in (3, 1):
        torch.testing.assert_close(runs[chunk].views, runs[4].views, atol=1e-5, rtol=0)
        assert runs[chunk].metrics["cross_view_spread_before_inversion"] == pytest.approx(
            runs[4].metrics["cross_view_spread_before_inversion"], rel=1e-5
        )
    # and the inversion still pulls the views together
    m = runs[1].metrics
    assert m["cross_view_spread"] < m["cross_view_spread_before_inversion"]


def test_short_memory_plans_checkpointed_chunks_and_gives_the_same_result(glctx, donut, monkeypatch):
    plain_backend = load_tiny(seed=0)
    plain = _run(glctx, plain_backend, donut)
    assert plain.metrics["inversion"]["view_chunk"] == 4 and not plain.metrics["inversion"]["checkpointing"]

    short = load_tiny(seed=0)
    per_view = short.decode_bytes(FAST["resolution"], grad=True)
    # room for about 1.5 views without checkpointing: checkpointing then fits more per chunk
    monkeypatch.setattr(chunks, "free_bytes", lambda device: int(1.5 * per_view / chunks.FREE_SHARE))
    monkeypatch.setattr("engine.texture.free_bytes", chunks.free_bytes)
    params = TextureParams(prompt="a donut", **FAST)
    chunk, checkpoint = inversion_plan(short, 4, params)
    assert checkpoint and 1 < chunk < 4
    assert not short.checkpointing  # planning leaves the model as it was
    spy = Spy(short)
    result = _run(glctx, short, donut)
    info = result.metrics["inversion"]
    assert info["checkpointing"] and info["view_chunk"] == chunk
    assert any(spy.checkpointed) and not short.checkpointing
    assert max(spy.grad_decode_sizes) == chunk
    torch.testing.assert_close(result.texture, plain.texture, atol=2e-4, rtol=0)


def test_fresh_and_previous_iteration_averages_both_reduce_the_spread(glctx, donut):
    from engine.texture import ViewTexels, decode_views, gan_inversion

    backend = OracleBackend(donut, color_shift=0.08, perturb="decoder")
    result = _run(glctx, backend, donut, invert=False)
    from engine.cameras import make_cameras
    from engine.project import view_weights
    from engine.raster import rasterize

    cams = make_cameras(4)
    buf = rasterize(glctx, donut.normalized_vertices(), donut.faces, cams, 64, uv=donut.uv)
    w = view_weights(buf.normal, buf.mask, buf.view_dirs)
    texels = ViewTexels(buf.uv, w, 64, torch.device("cpu"))
    latents = backend.encode(result.views)
    params = TextureParams(prompt="x", **{**FAST, "invert_steps": 10})
    losses = {}
    for fresh in (False, True):
        out, info = gan_inversion(
            backend, latents, texels, params, lambda *a: None, None, fresh_average=fresh
        )
        assert info["loss_last"] < info["loss_first"]
        losses[fresh] = info["loss_last"]
        assert decode_views(backend, out, Chunker(4, 4, torch.device("cpu"))).shape == (4, 3, 64, 64)
    assert losses[False] == pytest.approx(losses[True], rel=0.25)


def test_chunker_halves_on_cuda_out_of_memory_and_keeps_the_smaller_size():
    seen = []

    def fn(s: slice) -> torch.Tensor:
        n = s.stop - s.start
        seen.append(n)
        if n > 2:
            raise torch.OutOfMemoryError("CUDA out of memory. Tried to allocate 2.00 GiB")
        return torch.arange(s.start, s.stop)

    ch = Chunker(8, 8, torch.device("cuda"))
    assert ch.map(fn).tolist() == list(range(8))
    assert ch.chunk == 2 and seen[:2] == [8, 4]  # 8, then 4, then 2 views
    seen.clear()
    ch.map(fn)
    assert max(seen) == 2  # remembered
    with pytest.raises(torch.OutOfMemoryError):  # the CPU has no allocator to retry against
        Chunker(7, 8, torch.device("cpu")).map(fn)


def test_chunk_sizes_from_free_memory(monkeypatch):
    monkeypatch.setattr(chunks, "free_bytes", lambda device: 10 * 2**30)
    cpu = torch.device("cpu")
    assert auto_chunk(32, 1 * 2**30, cpu) == 6  # 60 % of 10 GiB
    assert auto_chunk(4, 1 * 2**30, cpu) == 4
    assert auto_chunk(32, 100 * 2**30, cpu) == 1  # never zero
    assert resolve_chunk(3, 8, 1e12, cpu) == 3 and resolve_chunk(16, 8, 1.0, cpu) == 8
    assert [(s.start, s.stop) for s in slices(7, 3)] == [(0, 3), (3, 6), (6, 7)]
    with pytest.raises(ValueError, match="view_chunk"):
        resolve_chunk(0, 8, 1.0, cpu)
    with pytest.raises(ValueError, match="view_chunk"):
        TextureParams(prompt="x", view_chunk=0).check()


def test_free_bytes_reads_the_host_on_cpu():
    assert chunks.free_bytes(torch.device("cpu")) > 2**26


def test_decoder_estimates_grow_with_resolution_and_shrink_with_checkpointing():
    tiny = load_tiny(seed=0)
    small, big = tiny.decode_bytes(128, grad=True), tiny.decode_bytes(512, grad=True)
    assert big == pytest.approx(16 * small, rel=0.05)
    assert tiny.decode_bytes(512, grad=False) < big
    tiny.set_checkpointing(True)
    assert tiny.checkpointing and tiny.decode_bytes(512, grad=True) < big
    tiny.set_checkpointing(False)
    assert not tiny.checkpointing


def test_an_inversion_that_overflows_keeps_its_last_finite_latents(glctx, donut):
    from engine.texture import gan_inversion

    tiny, texels, latents, initial = _inversion_inputs(glctx, donut)
    decode, calls = tiny.decode, []

    def overflowing(z, views=None):  # as an fp16 backward can: the 8th decode with grad is inf
        out = decode(z, views=views)
        if torch.is_grad_enabled():
            calls.append(1)
            if len(calls) >= 8:
                out = out * float("inf")
        return out

    tiny.decode = overflowing
    params = TextureParams(prompt="x", **{**FAST, "invert_steps": 20, "invert_tol": 0.0})
    out, info = gan_inversion(tiny, latents, texels, params, lambda *a: None, None, initial=initial)
    assert info["stopped_nonfinite"] and info["steps_run"] == 10
    assert bool(torch.isfinite(out).all()) and not torch.equal(out, latents)  # the 5 good steps stay
