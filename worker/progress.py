"""A running job's progress as the worker reports it: the record's snapshot and the event stream
(throttled), the whole job's fraction and ETA from each model's measured stage rates, the progress
webhooks, and the service log's line per stage."""

from __future__ import annotations

import logging
import time

from engine.costs import DEFAULT_STAGE_RATES
from service.domain.webhooks_sender import queue_delivery
from worker.context import WorkerContext
from worker.redis_retry import wait_for_redis

log = logging.getLogger("meshtex.worker")

RATE_MEMORY = 0.5  # weight of the old rate in the moving average
PROGRESS_WEBHOOK_EVERY_S = 1.0
PROGRESS_EVERY_S = 0.25


class Reporter:
    """Progress into the record (snapshot) and the stream (throttled), with a whole-job fraction and
    ETA: the running stage's remaining time from its own pace, plus every later stage's expected
    seconds (its work, from the job's parameters, times its model's measured seconds per unit)."""

    def __init__(self, ctx: WorkerContext, view: dict, started: float) -> None:
        """``view``: the job's record as this worker last wrote it (what its webhooks carry)."""
        self.ctx, self.view, self.job_id, self.started = ctx, view, view["id"], started
        self.last_hook = -1e9
        self.stage: str | None = None
        self.stage_started = started
        self.last_emit = 0.0
        self.stage_seconds: dict[str, float] = {}  # every stretch of a stage summed
        self.share: dict[str, float] = {}  # each stage's share done: its last step / total
        self.work: dict[str, float] = {}
        self.rates: dict[str, float] = dict(DEFAULT_STAGE_RATES)
        self.planned_rates: dict[str, float] = dict(self.rates)  # as the job started
        self.model: str | None = None
        self.floor = 0.0  # the fraction shown so far: it never goes back

    def plan(self, model: str, work: dict[str, float]) -> None:
        """The job's stages in order with their units of work, and the model that runs them."""
        self.model, self.work = model, dict(work)
        stored = self.ctx.store.r.hgetall(self.ctx.store.k_stage_rates(model))
        for key, value in stored.items():
            self.rates[key.decode() if isinstance(key, bytes) else key] = float(value)
        self.planned_rates = dict(self.rates)

    def expected(self, stage: str) -> float:
        return self.work.get(stage, 0.0) * self.rates.get(stage, 1.0)

    def _finish_stage(self, t: float) -> None:
        """End a stretch of the running stage. A job with variants runs the per-look stages (invert,
        fill, bake) once per look, so a stage may come back: its stretches add up, and its rate is
        learnt from their sum against the rate the job started with (the last stretch's is kept)."""
        store, stage = self.ctx.store, self.stage
        seconds = t - self.stage_started
        self.stage_seconds[stage] = spent = self.stage_seconds.get(stage, 0.0) + seconds
        store.record_stage(stage, seconds)
        units = self.work.get(stage, 0.0)
        if self.model and units > 0:
            before = self.planned_rates.get(stage, spent / units)
            rate = RATE_MEMORY * before + (1 - RATE_MEMORY) * spent / units
            self.rates[stage] = rate
            store.r.hset(store.k_stage_rates(self.model), stage, rate)

    def eta(self, stage: str, step: int, total: int, t: float) -> float | None:
        if not self.work:
            return None
        in_stage = self.stage_seconds.get(stage, 0.0) + t - self.stage_started
        if total > 1 and step > 0:
            current = in_stage * (total - step) / step
        else:
            current = max(0.0, self.expected(stage) - in_stage)
        names = list(self.work)
        later = names[names.index(stage) + 1 :] if stage in names else []
        return current + sum(self.expected(s) * (1.0 - self.share.get(s, 0.0)) for s in later)

    def __call__(self, stage: str, step: int, total: int) -> None:
        store = self.ctx.store
        t = time.monotonic()
        new_stage = stage != self.stage
        if new_stage:
            if self.stage is not None:
                self._finish_stage(t)
            self.stage, self.stage_started = stage, t
            log.info("job %s: stage %s (%.1f s in)", self.job_id, stage, t - self.started)
            store.add_event(self.job_id, "stage", {"stage": stage})
            notify(self.ctx, {**self.view, "progress": {"stage": stage}}, "stage")
        self.share[stage] = step / total if total > 0 else 1.0
        elapsed = t - self.started
        eta = self.eta(stage, step, total, t)
        fraction = 0.0 if eta is None else min(0.999, elapsed / max(elapsed + eta, 1e-9))
        fraction = self.floor = max(self.floor, fraction)
        snapshot = {
            "stage": stage,
            "step": step,
            "total": total,
            "fraction": round(fraction, 4),
            "eta_s": None if eta is None else round(eta, 1),
        }
        # a new stage is written at once: the record never names a stage the job has left
        if new_stage or t - self.last_emit >= PROGRESS_EVERY_S or step == total:
            self.last_emit = t
            store.update(self.job_id, progress=snapshot, heartbeat_at=time.time())
            store.add_event(self.job_id, "progress", snapshot)
            self.view = {**self.view, "progress": snapshot}
            if t - self.last_hook >= PROGRESS_WEBHOOK_EVERY_S:  # progress webhooks at most once a second
                self.last_hook = t
                notify(self.ctx, self.view, "progress")

    def finish(self) -> None:
        if self.stage is not None:
            self("done", 1, 1)

    def end_stage(self) -> None:
        """Record the running stage's time (the step ends here; another worker goes on)."""
        if self.stage is not None:
            self._finish_stage(time.monotonic())
            self.stage = None


def notify(ctx: WorkerContext, view: dict, event: str) -> None:
    """Queue a webhook delivery of ``view`` (the job as this worker last wrote it, not read again) when
    the job asked for this event; the sender thread posts it, off the GPU path."""
    if view.get("webhook_url") and event in (view.get("webhook_events") or []):
        wait_for_redis(
            lambda: queue_delivery(ctx.redis, ctx.settings.key_prefix, view, event), ctx.stop, "webhook"
        )
