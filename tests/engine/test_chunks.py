"""View chunks and the memory budget: batched work over views in chunks gives the unchunked result, never
takes more views at once than its chunk, is sized from the budget and one view's measured cost (a fake
CUDA probe, and the real host probe), halves on CUDA out-of-memory, and checkpoints the decoder when
that fits more views."""

from __future__ import annotations

import pytest
import torch

from engine.backends.oracle import OracleBackend, OracleOptions
from engine.backends.tiny import load_tiny
from engine.chunks import Chunker, HostProbe, MemoryBudget, MemoryProbe, slices
from engine.params import TextureParams, parse_memory
from engine.pipeline.context import JobContext
from engine.pipeline.texture import texture_mesh
from tests.engine.conftest import fast

# small views and latents, and enough inversion steps to compare a chunked inversion with a whole one
FAST = fast(resolution=64, invert_steps=6, invert_texture_size=64, latent_texture_size=32)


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


def _run(glctx, backend, mesh, memory=None, **extra):
    params = TextureParams(prompt="a donut", **{**FAST, **extra})
    return texture_mesh(mesh, JobContext(backend, glctx, params, memory=memory))


def test_one_view_at_a_time_gives_the_all_views_result_with_tiny(glctx, small_donut):
    whole, one = load_tiny(seed=0), load_tiny(seed=0)
    spy_whole, spy_one = Spy(whole), Spy(one)
    a = _run(glctx, whole, small_donut, view_chunk=4)
    b = _run(glctx, one, small_donut, view_chunk=1)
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


def _inversion_inputs(glctx, small_donut):
    """tiny, the texels of 4 views at 64², random latents and their decodes."""
    from engine.geometry.cameras import make_cameras
    from engine.geometry.project import view_weights
    from engine.geometry.raster import rasterize
    from engine.pipeline.views import ViewTexels, decode_views

    tiny = load_tiny(seed=0)
    buf = rasterize(
        glctx, small_donut.normalized_vertices(), small_donut.faces, make_cameras(4), 64, uv=small_donut.uv
    )
    texels = ViewTexels(buf.uv, view_weights(buf.normal, buf.mask, buf.view_dirs), 64, torch.device("cpu"))
    latents = torch.randn(4, 4, 8, 8, generator=torch.Generator().manual_seed(0))
    return tiny, texels, latents, decode_views(tiny, latents, Chunker(4, 4, torch.device("cpu")))


def test_one_pass_gradient_in_chunks_equals_the_whole_batch(glctx, small_donut):
    """The inversion's gradient is a sum over views: chunking changes only the float rounding."""
    from engine.pipeline.inversion import inversion_pass
    from engine.pipeline.views import decode_views

    tiny, texels, latents, initial = _inversion_inputs(glctx, small_donut)
    cpu = torch.device("cpu")
    average = texels.sums(initial, slice(0, 4))[0].sum(0) / texels.total.clamp_min(1e-8)[:, None]
    grads, losses = {}, {}
    for chunk in (4, 3, 1):
        param = latents.clone().requires_grad_(True)
        loss, value_sum = inversion_pass(tiny, param, texels, average, Chunker(4, chunk, cpu))
        grads[chunk], losses[chunk] = param.grad.clone(), float(loss)
        assert value_sum.shape == (64 * 64, 3)
    assert float(grads[4].abs().max()) > 0
    # float32: a few ulps of the largest gradient entry per summed chunk
    tol = 8 * torch.finfo(torch.float32).eps * float(grads[4].abs().max())
    for chunk in (3, 1):
        torch.testing.assert_close(grads[chunk], grads[4], atol=tol, rtol=1e-5)
        assert losses[chunk] == pytest.approx(losses[4], rel=1e-5)
    with torch.no_grad():
        again = decode_views(tiny, latents, Chunker(4, 2, cpu))
    torch.testing.assert_close(again, initial, atol=1e-6, rtol=0)


@pytest.mark.slow  # about 7 s or more alone: the full tier
def test_inversion_in_chunks_of_one_view_follows_all_views_at_once(glctx, small_donut):
    """20 Adam steps chunked and not. Adam's first steps are sign-like where a residual is near 0, so
    float32 rounding (~1e-7 relative) can flip single entries by a step of ``lr``: the latents agree
    far closer than lr on average and within a few steps at the worst entry. (In fp16 on CUDA the
    same holds with fp16's rounding; the exact check is one pass's gradient, above.)"""
    from engine.pipeline.inversion import gan_inversion

    tiny, texels, latents, initial = _inversion_inputs(glctx, small_donut)
    out = {}
    for chunk in (4, 2, 1):
        params = TextureParams(prompt="x", **{**FAST, "invert_steps": 20}, view_chunk=chunk)
        out[chunk] = gan_inversion(JobContext(tiny, None, params), latents, texels, initial=initial)
        assert out[chunk][1]["view_chunk"] == chunk
    lr = TextureParams(prompt="x").invert_lr
    for chunk in (2, 1):
        diff = (out[chunk][0] - out[4][0]).abs()
        assert float(diff.mean()) < 0.05 * lr and float(diff.max()) < 20 * lr
        assert out[chunk][1]["loss_last"] == pytest.approx(out[4][1]["loss_last"], rel=1e-3)
    assert out[4][1]["loss_last"] < 0.8 * out[4][1]["loss_first"]


class FakeCudaProbe(MemoryProbe):
    """A CUDA allocator's counters without a GPU: ``resident`` bytes always live, and each costed
    call raises the high-water mark by its views' cost."""

    device = torch.device("cuda")

    def __init__(self, resident: int) -> None:
        self.live = self.mark = resident

    def current(self) -> int:
        return self.live

    def peak(self) -> int:
        return self.mark

    def reset_peak(self) -> None:
        self.mark = self.live

    def spend(self, nbytes: int) -> None:
        self.mark = max(self.mark, self.live + nbytes)


MiB = 2**20
COSTS = {"unet": 100 * MiB, "decode": 50 * MiB, "grad": 400 * MiB, "grad_ckpt": 200 * MiB}


def costed(backend, probe: FakeCudaProbe) -> Spy:
    """Spy on ``backend`` and make each call cost COSTS per view in ``probe``."""
    spy = Spy(backend)
    decode, predict = backend.decode, backend.predict_noise

    def decode_costed(latents, views=None):
        if torch.is_grad_enabled():
            per = COSTS["grad_ckpt"] if backend.checkpointing else COSTS["grad"]
        else:
            per = COSTS["decode"]
        probe.spend(per * latents.shape[0])
        return decode(latents, views=views)

    def predict_costed(latents, *args, **kwargs):
        probe.spend(COSTS["unet"] * latents.shape[0])
        return predict(latents, *args, **kwargs)

    backend.decode, backend.predict_noise = decode_costed, predict_costed
    return spy


def test_auto_chunks_follow_the_budget_from_each_stages_measured_cost(glctx, small_donut):
    """A 6-view job whose budget leaves 1 GiB above the resident model: 0.9 GiB of room holds 9 UNet
    views, 18 decodes, 2 plain decode-and-backward views, or 4 checkpointed ones."""
    probe = FakeCudaProbe(resident=3 * 2**30)
    budget = MemoryBudget(probe.live + 2**30, probe)
    backend = load_tiny(seed=0)
    spy = costed(backend, probe)
    result = _run(glctx, backend, small_donut, views=6, memory=budget)
    stages = result.metrics["memory"]["stages"]
    assert stages["unet"]["per_view_bytes"] == COSTS["unet"] and stages["unet"]["chunk"] == 6
    assert stages["decode"]["per_view_bytes"] == COSTS["decode"] and stages["decode"]["chunk"] == 6
    inv = stages["invert"]
    assert inv["per_view_bytes"] == COSTS["grad"]
    assert inv["per_view_bytes_checkpointed"] == COSTS["grad_ckpt"]
    assert inv["checkpointing"] and inv["chunk"] == 4
    assert result.metrics["inversion"]["view_chunk"] == 4 and result.metrics["inversion"]["checkpointing"]
    # the first chunk of each stage measured one view; nothing larger than its chunk ran
    assert spy.unet_sizes[:2] == [1, 5] and max(spy.unet_sizes) == 6
    assert spy.grad_decode_sizes[:4] == [1, 1, 4, 4] and max(spy.grad_decode_sizes) == 4
    assert not backend.checkpointing  # the job leaves the model as it was
    report = result.metrics["memory"]
    assert report["budget_bytes"] == budget.limit and report["device"] == "cuda"
    assert report["peak_bytes"] <= budget.limit and report["within_budget"]


def test_a_tighter_budget_gives_smaller_chunks_and_the_same_texture(glctx, small_donut):
    probe = FakeCudaProbe(resident=3 * 2**30)
    roomy = load_tiny(seed=0)
    costed(roomy, probe)
    wide = _run(glctx, roomy, small_donut, memory=MemoryBudget(probe.live + 8 * 2**30, probe))
    assert wide.metrics["memory"]["stages"]["invert"]["chunk"] == 4
    assert not wide.metrics["memory"]["stages"]["invert"]["checkpointing"]

    probe = FakeCudaProbe(resident=3 * 2**30)
    tight = load_tiny(seed=0)
    spy = costed(tight, probe)
    # 0.9 x 300 MiB of room: 2 UNet views, 5 decodes, no plain decode-and-backward view (so 1, the
    # least) and 1 checkpointed one: checkpointing fits no more, so it is not kept
    narrow = _run(glctx, tight, small_donut, memory=MemoryBudget(probe.live + 300 * MiB, probe))
    stages = narrow.metrics["memory"]["stages"]
    assert stages["unet"]["chunk"] == 2 and max(spy.unet_sizes) == 2
    assert stages["decode"]["chunk"] == 4  # 5 fit; there are 4 views
    assert stages["invert"]["chunk"] == 1 and not stages["invert"]["checkpointing"]
    assert max(spy.grad_decode_sizes) == 1
    assert not narrow.metrics["memory"]["within_budget"]  # one view costs more than the budget holds
    torch.testing.assert_close(narrow.texture, wide.texture, atol=2e-4, rtol=0)


def test_the_budgets_job_peak_survives_the_probes_resets():
    probe = FakeCudaProbe(resident=100)
    budget = MemoryBudget(10_000, probe)
    budget.start()
    probe.spend(5_000)
    base = budget.begin_measure()  # resets the probe's mark, not the job's
    assert probe.peak() == 100 and base == 100
    probe.spend(300)
    assert budget.end_measure(base) == 300
    assert budget.job_peak() == 5_100 and budget.report()["within_budget"]
    assert budget.fit(32, 900, base) == 8  # 0.8 * (10000 - 100) // 900
    assert budget.fit(4, 900, base) == 4 and budget.fit(32, 10**9, base) == 1  # never zero


def test_the_host_probe_sees_an_allocation_after_a_reset():
    probe = HostProbe()
    probe.reset_peak()
    before = probe.current()
    block = torch.ones(64 * MiB // 4)  # 64 MiB, touched
    assert probe.peak() - before > 48 * MiB
    del block
    probe.reset_peak()
    assert probe.peak() - probe.current() < 48 * MiB  # the mark restarts at what is in use


@pytest.mark.slow  # >= 10 s: the full tier
def test_a_real_cpu_budget_chunks_a_job_and_holds_its_peak(glctx, small_donut):
    """The host probe on whole tiny jobs at 256²: after a warm-up, one with room to spare measures one
    view's decode-and-backward cost; a budget of the resident process plus 2.6 such views then makes the
    inversion run 2 views a chunk, and the process stays under the budget."""
    backend = load_tiny(seed=0)
    params = TextureParams(prompt="a donut", **{**FAST, "resolution": 256, "steps": 2, "invert_steps": 2})
    texture_mesh(small_donut, JobContext(backend, glctx, params))  # warm: first-call kernels and caches
    roomy = texture_mesh(
        small_donut, JobContext(backend, glctx, params, memory=MemoryBudget(2**40, HostProbe()))
    )
    per_view = roomy.metrics["memory"]["stages"]["invert"]["per_view_bytes"]
    assert per_view > 16 * MiB  # a 256² decode-and-backward of tiny is over a hundred MiB
    assert roomy.metrics["memory"]["stages"]["invert"]["chunk"] == 4
    probe = HostProbe()
    probe.reset_peak()
    limit = probe.current() + int(2.6 * per_view)
    result = texture_mesh(
        small_donut, JobContext(backend, glctx, params, memory=MemoryBudget(limit, HostProbe()))
    )
    report = result.metrics["memory"]
    assert 1 <= report["stages"]["invert"]["chunk"] < 4
    assert report["peak_bytes"] <= limit, report


def test_chunks_keep_each_views_identity_with_the_oracle(glctx, small_donut):
    """The oracle's decoder shifts each view's colours its own way: a chunk must know its views."""
    runs = {}
    for chunk in (4, 3, 1):
        backend = OracleBackend(small_donut, OracleOptions(color_shift=0.08, perturb="decoder"))
        runs[chunk] = _run(glctx, backend, small_donut, view_chunk=chunk)
    for chunk in (3, 1):
        torch.testing.assert_close(runs[chunk].views, runs[4].views, atol=1e-5, rtol=0)
        assert runs[chunk].metrics["cross_view_spread_before_inversion"] == pytest.approx(
            runs[4].metrics["cross_view_spread_before_inversion"], rel=1e-5
        )
    # and the inversion still pulls the views together
    m = runs[1].metrics
    assert m["cross_view_spread"] < m["cross_view_spread_before_inversion"]


def test_fresh_and_previous_iteration_averages_both_reduce_the_spread(glctx, small_donut):
    from engine.pipeline.inversion import gan_inversion
    from engine.pipeline.views import ViewTexels, decode_views

    backend = OracleBackend(small_donut, OracleOptions(color_shift=0.08, perturb="decoder"))
    result = _run(glctx, backend, small_donut, invert=False)
    from engine.geometry.cameras import make_cameras
    from engine.geometry.project import view_weights
    from engine.geometry.raster import rasterize

    cams = make_cameras(4)
    buf = rasterize(glctx, small_donut.normalized_vertices(), small_donut.faces, cams, 64, uv=small_donut.uv)
    w = view_weights(buf.normal, buf.mask, buf.view_dirs)
    texels = ViewTexels(buf.uv, w, 64, torch.device("cpu"))
    latents = backend.encode(result.views)
    params = TextureParams(prompt="x", **{**FAST, "invert_steps": 10})
    losses = {}
    for fresh in (False, True):
        out, info = gan_inversion(JobContext(backend, None, params), latents, texels, fresh_average=fresh)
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


def test_chunk_settings_and_slices():
    cpu = torch.device("cpu")
    assert Chunker(8, 3, cpu).chunk == 3 and Chunker(8, 16, cpu).chunk == 8
    assert Chunker(8, "auto", cpu).chunk == 8  # no budget: all views at once
    assert [(s.start, s.stop) for s in slices(7, 3)] == [(0, 3), (3, 6), (6, 7)]
    for bad in (0, -1, "big", True):
        with pytest.raises(ValueError, match="view_chunk"):
            Chunker(8, bad, cpu)
    with pytest.raises(ValueError, match="view_chunk"):
        TextureParams(prompt="x", view_chunk=0).check()


def test_memory_sizes_parse_with_units_and_refuse_nonsense():
    assert parse_memory("12GiB") == 12 * 2**30 and parse_memory("11.5 GiB") == int(11.5 * 2**30)
    assert parse_memory("8G") == 8 * 10**9 and parse_memory("512MiB") == 512 * MiB
    assert parse_memory(2**31) == 2**31 and parse_memory("auto") is None
    for bad in ("", "twelve", "12XB", "-1GiB", "0", "nan", "inf", "1MiB", True):
        with pytest.raises(ValueError, match="memory_budget"):
            parse_memory(bad)
    budget = MemoryBudget.for_device("cpu", "2GiB")
    assert budget.limit == 2 * 2**30 and isinstance(budget.probe, HostProbe)
    assert MemoryBudget.for_device("cpu").limit == MemoryBudget.for_device("cpu", "auto").limit


def test_an_inversion_that_overflows_keeps_its_last_finite_latents(glctx, small_donut):
    from engine.pipeline.inversion import gan_inversion

    tiny, texels, latents, initial = _inversion_inputs(glctx, small_donut)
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
    out, info = gan_inversion(JobContext(tiny, None, params), latents, texels, initial=initial)
    assert info["stopped_nonfinite"] and info["steps_run"] == 10
    assert bool(torch.isfinite(out).all()) and not torch.equal(out, latents)  # the 5 good steps stay


def test_the_host_probe_settles_before_every_chunk():
    """Freed heap handed back before each chunk: a chunk of another size cannot reuse the last one's
    pages, so without it the resident set grows by a chunk at each change of chunk size."""
    probe = HostProbe()
    settled = []
    probe.settle = lambda: settled.append(probe.current())  # type: ignore[method-assign]
    budget = MemoryBudget(probe.current() + 10 * 2**30, probe)
    budget.start()
    chunker = Chunker(5, "auto", torch.device("cpu"), budget=budget, stage="decode")
    parts = list(chunker.slices())
    assert parts == [slice(0, 1), slice(1, 5)]
    assert len(settled) == 1  # the measured view starts from a reset, which settles itself
    fixed = Chunker(5, 2, torch.device("cpu"), budget=budget)
    assert [*fixed.slices()] == [slice(0, 2), slice(2, 4), slice(4, 5)]
    assert len(settled) == 4


def test_settling_hands_freed_heap_back():
    probe = HostProbe()
    probe.settle()
    before = probe.current()
    blocks = [torch.ones(16 * 2**10) for _ in range(1536)]  # 64 KiB blocks: heap, not mmap
    del blocks[::2]  # freed in the middle of the heap: glibc keeps them resident
    filled = probe.current()
    probe.settle()
    assert filled - probe.current() > 24 * MiB, (before, filled, probe.current())
