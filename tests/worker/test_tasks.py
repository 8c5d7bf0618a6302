"""The job function's progress: a whole-job fraction and ETA from each stage's expected work, and
stage rates learned per model; the worker's default quality."""

from __future__ import annotations

import time

import fakeredis
import pytest

from service.domain.settings import Settings
from service.domain.store import JobStore
from tests.service.helpers import running_job
from worker import progress as reporting
from worker import tasks
from worker.context import WorkerContext


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def ctx():
    r = fakeredis.FakeStrictRedis()
    store = JobStore(r)
    return WorkerContext(settings=Settings(), redis=r, store=store, storage=None, name="w", device="cpu")


def test_the_eta_covers_every_stage_left_and_the_fraction_is_of_the_whole_job(ctx, monkeypatch):
    clock = Clock()
    monkeypatch.setattr(tasks.time, "monotonic", clock)
    job_id = running_job(ctx.store, attempts=1, worker="w")
    report = reporting.Reporter(ctx, ctx.store.get(job_id), clock())
    report("load", 0, 1)
    assert ctx.store.get(job_id)["progress"]["eta_s"] is None  # nothing planned yet
    work = {"load": 1.0, "diffuse": 10.0, "invert": 4.0, "export": 1.0}
    report.plan("tiny", work)
    rates = reporting.DEFAULT_STAGE_RATES
    clock.t += 2.0
    report("diffuse", 0, 10)
    expected_rest = 10 * rates["diffuse"] + 4 * rates["invert"] + 1 * rates["export"]
    progress = ctx.store.get(job_id)["progress"]
    assert progress["eta_s"] == pytest.approx(expected_rest, abs=0.1)
    # half the steps in 6 s: 6 s more for diffuse, then the later stages as expected
    clock.t += 6.0
    report("diffuse", 5, 10)
    progress = ctx.store.get(job_id)["progress"]
    later = 4 * rates["invert"] + 1 * rates["export"]
    assert progress["eta_s"] == pytest.approx(6.0 + later, abs=0.1)
    assert progress["fraction"] == pytest.approx(8.0 / (8.0 + 6.0 + later), abs=1e-3)
    # the fraction and the ETA move the right way through the job
    clock.t += 6.0
    report("invert", 0, 4)
    after = ctx.store.get(job_id)["progress"]
    assert after["fraction"] > progress["fraction"] and after["eta_s"] < progress["eta_s"]


def test_finished_stages_teach_their_model_its_seconds_per_unit(ctx, monkeypatch):
    clock = Clock()
    monkeypatch.setattr(tasks.time, "monotonic", clock)
    job_id = running_job(ctx.store, attempts=1, worker="w")
    report = reporting.Reporter(ctx, ctx.store.get(job_id), clock())
    report.plan("tiny", {"load": 1.0, "diffuse": 10.0, "export": 1.0})
    report("diffuse", 0, 10)
    clock.t += 30.0  # 3 s per unit against the default 0.5
    report("export", 0, 1)
    stored = float(ctx.redis.hget(ctx.store.k_stage_rates("tiny"), "diffuse"))
    old = reporting.DEFAULT_STAGE_RATES["diffuse"]
    assert stored == pytest.approx(reporting.RATE_MEMORY * old + (1 - reporting.RATE_MEMORY) * 3.0)
    # the next job of that model plans with what was learned; another model does not
    nxt = reporting.Reporter(ctx, ctx.store.get(job_id), clock())
    nxt.plan("tiny", {"diffuse": 10.0})
    assert nxt.expected("diffuse") == pytest.approx(10 * stored)
    other = reporting.Reporter(ctx, ctx.store.get(job_id), clock())
    other.plan("sd2-depth", {"diffuse": 10.0})
    assert other.expected("diffuse") == pytest.approx(10 * old)


def test_a_stage_that_comes_back_for_each_look_counts_its_whole_time(ctx, monkeypatch):
    """A job with two looks runs invert then bake once per look: the second stretch of a stage goes on
    from the first (its ETA, what is left of the later stages) and its rate is learnt from both."""
    clock = Clock()
    monkeypatch.setattr(tasks.time, "monotonic", clock)
    job_id = running_job(ctx.store, attempts=1, worker="w")
    report = reporting.Reporter(ctx, ctx.store.get(job_id), clock())
    report.plan("tiny", {"load": 1.0, "invert": 10.0, "bake": 2.0, "export": 1.0})
    report("invert", 0, 20)
    clock.t += 10.0
    report("invert", 10, 20)
    report("bake", 0, 2)
    clock.t += 1.0
    report("bake", 1, 2)
    report("invert", 10, 20)  # the second look: 10 s spent on half the steps
    later = report.expected("bake") * 0.5 + report.expected("export")
    assert report.eta("invert", 10, 20, clock()) == pytest.approx(10.0 + later)
    clock.t += 10.0
    report("invert", 20, 20)
    report("bake", 1, 2)
    clock.t += 1.0
    report("bake", 2, 2)
    report("export", 0, 1)
    assert report.stage_seconds["invert"] == pytest.approx(20.0)
    stored = float(ctx.redis.hget(ctx.store.k_stage_rates("tiny"), "invert"))
    old = reporting.DEFAULT_STAGE_RATES["invert"]
    assert stored == pytest.approx(reporting.RATE_MEMORY * old + (1 - reporting.RATE_MEMORY) * 20.0 / 10.0)


def test_default_quality_is_draft_for_tiny_unless_configured(ctx):
    assert ctx.default_quality("tiny") == "draft"
    assert ctx.default_quality("sd2-depth") == "standard"
    ctx.settings = Settings(default_quality="high")
    assert ctx.default_quality("tiny") == "high"


def test_a_param_error_is_invalid_params_and_any_other_value_error_is_internal():
    from engine.errors import ParamError

    assert tasks._classify(ParamError("steps: too many"), False, False) == (
        "failed",
        {"code": "invalid_params", "message": "steps: too many"},
    )
    status, error = tasks._classify(ValueError("shapes do not match"), False, False)
    assert status == "failed" and error["code"] == "internal_error"  # a bug, not the caller's input


def test_progress_webhooks_are_sent_at_most_once_a_second_per_job(monkeypatch):
    import threading

    import fakeredis

    from service.domain.store import JobStore, now

    sent = []
    monkeypatch.setattr(reporting, "queue_delivery", lambda r, p, rec, event: sent.append((event, rec)))
    store = JobStore(fakeredis.FakeRedis(), prefix="meshtex")
    rec = {
        "id": "job-1",
        "kind": "texture",
        "owner": "alice",
        "status": "running",
        "created_at": now(),
        "params": {},
        "progress": {"stage": "load"},
        "attempts": 1,
        "webhook_url": "https://hooks.example.com/x",
        "webhook_events": ["progress", "stage"],
    }
    store.create(rec)
    reads = []
    monkeypatch.setattr(store, "get", lambda job_id: reads.append(job_id))

    class Ctx:
        redis, stop = store.r, threading.Event()
        settings = type("S", (), {"key_prefix": "meshtex"})()

    Ctx.store = store
    report = reporting.Reporter(Ctx(), rec, time.monotonic())
    for step in range(1, 51):
        report("diffuse", step, step)  # a finished step is always written to the record and stream
    assert store.r.xlen(store.k_events("job-1")) == 51  # the stage and 50 progress events
    events = [e for e, _ in sent]
    assert events[0] == "stage" and events.count("progress") == 1  # 50 within a second: one webhook
    assert sent[-1][1]["progress"]["stage"] == "diffuse"
    assert reads == []  # the webhooks carry the worker's own view of the job, not a re-read record
