"""The GPU worker: an RQ worker that never forks (CUDA cannot survive a fork) and keeps its model loaded
across jobs, with its own heartbeat, cooperative cancel, a graceful stop and webhook delivery on a side
thread. Runs in the main thread (``meshtex worker``) or as a thread (embedded ``meshtex serve``)."""

from __future__ import annotations

import contextlib
import logging
import os
import socket
import threading
import time
import uuid

from rq.serializers import JSONSerializer

from engine.registry import backend_spec
from service.domain.queue import reap_lost_jobs, rq_queue
from service.domain.scratch import sweep_leftovers
from service.domain.settings import Settings
from service.domain.storage import open_storage
from service.domain.store import JobStore
from worker.context import WorkerContext, describe_devices, pick_device, register, unregister
from worker.redis_retry import REDIS_BACKOFF_S, PatientRedis, redis_errors
from worker.rq_worker import ThreadSafeWorker

log = logging.getLogger("meshtex.worker")


def heartbeat(ctx: WorkerContext, model_loaded: bool, store: JobStore | None = None) -> None:
    """Say this worker is alive (and refresh its current job's heartbeat_at) for worker_ttl_s. A
    preparation-only worker runs no model: it offers none."""
    info = {
        "name": ctx.name,
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "device": ctx.device,
        "gl_renderer": ctx.glctx.renderer if ctx.glctx is not None else None,
        "model_loaded": model_loaded and ctx.role != "prep",
        "role": ctx.role,
        "queues": list(ctx.queues),
        "models": ctx.models(),
        "current_job": ctx.current_job,
        "memory": ctx.memory_room(),
        "jobs_done": ctx.jobs_done,
        "at": time.time(),
    }
    (store or ctx.store).beat(ctx.name, info, ctx.settings.worker_ttl_s, ctx.current_job)


def default_queues(settings: Settings) -> tuple[str, ...]:
    """The model queue, then the preparation queue when ``MESHTEX_GPU_PREPARES_WHEN_IDLE`` is set."""
    if settings.prep_queue_name and settings.gpu_prepares_when_idle:
        return (settings.queue_name, settings.prep_queue_name)
    return (settings.queue_name,)


def _make_context(
    settings: Settings,
    redis,
    stop: threading.Event,
    device: str | None,
    name: str | None,
    queues: tuple[str, ...] | None,
) -> WorkerContext:
    """The worker's context (its patient store, storage, name, device, queues and role); raises
    ValueError for a queue that is neither the model queue nor the preparation queue."""
    store = JobStore(
        PatientRedis(redis, stop),
        prefix=settings.key_prefix,
        ttl_s=settings.job_ttl_s,
        events_max_len=settings.events_max_len,
    )
    ctx = WorkerContext(
        settings=settings,
        redis=redis,
        store=store,
        storage=open_storage(settings.storage_url, block_size=settings.storage_part_bytes),
        name=name or f"{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:6]}",
        device=device or pick_device(settings.device),
        stop=stop,
        queues=tuple(queues or default_queues(settings)),
    )
    ctx.role = "prep" if settings.prep_queue_name and ctx.queues == (settings.prep_queue_name,) else "gpu"
    if not ctx.queues or any(q not in (settings.queue_name, settings.prep_queue_name) for q in ctx.queues):
        raise ValueError(
            f"queues must name {settings.queue_name!r} or the preparation queue "
            f"{settings.prep_queue_name!r} (MESHTEX_PREP_QUEUE_NAME), got {list(ctx.queues)}"
        )
    return ctx


def _start_heartbeat(ctx: WorkerContext, redis, loaded: threading.Event) -> tuple[threading.Event, JobStore]:
    """Start the heartbeat thread (every worker_heartbeat_s until the returned event is set); returns
    that stop event and the beat thread's own store."""
    settings = ctx.settings
    beat_stop = threading.Event()
    # the beat thread's own store on the plain client: a Redis outage fails one beat, and the next beat
    # (worker_heartbeat_s later) tries again, rather than waiting in the patient client's backoff
    beat_store = JobStore(redis, prefix=settings.key_prefix, ttl_s=settings.job_ttl_s)

    def beat() -> None:
        while not beat_stop.is_set():
            try:
                heartbeat(ctx, loaded.is_set(), beat_store)
            except Exception:  # pragma: no cover - Redis hiccup; the next beat retries
                log.exception("heartbeat failed")
            beat_stop.wait(settings.worker_heartbeat_s)

    beater = threading.Thread(target=beat, name="meshtex-heartbeat", daemon=True)
    beater.start()
    return beat_stop, beat_store


def _load_model(ctx: WorkerContext, preload: bool) -> None:
    """Set up the device, resolve (and with ``preload`` load) the default model, and say what runs."""
    if ctx.settings.deterministic:
        from engine.backends import deterministic_cuda

        deterministic_cuda(ctx.device)
    describe_devices(ctx)
    model = ctx.resolve_model("auto")
    if preload and ctx.role != "prep":
        ctx.backend(model)
    quality = ctx.default_quality(model)
    warning = backend_spec(model).warning
    if ctx.role == "prep":
        log.warning("worker %s: preparation only (queue %s), no model", ctx.name, ctx.queues[0])
    else:
        log.warning(
            "worker %s: model %s; texture jobs that name no quality run the %r preset%s",
            ctx.name,
            model,
            quality,
            f" ({model}: {warning})" if warning else "",
        )


def _work_loop(ctx: WorkerContext, worker: ThreadSafeWorker, max_jobs: int | None) -> int:
    """Reap lost jobs and run one job at a time until stopped or ``max_jobs`` ran, waiting out Redis
    outages with a backoff. Returns the jobs run."""
    settings, store = ctx.settings, ctx.store
    done = 0
    failures = 0
    while not ctx.stop.is_set():
        before = ctx.jobs_done
        try:
            reap_lost_jobs(store, settings.queue_name, settings.max_attempts, stale_s=settings.reap_stale_s)
            worker.work(burst=True, max_jobs=1, logging_level="WARNING")
            failures = 0
        except redis_errors() as exc:  # Redis is down or restarting: wait, then go on
            failures += 1
            if failures in (1, 10) or failures % 60 == 0:
                log.warning("worker %s: redis unavailable (%s); waiting", ctx.name, exc)
            ctx.stop.wait(REDIS_BACKOFF_S[min(failures - 1, len(REDIS_BACKOFF_S) - 1)])
            continue
        done += ctx.jobs_done - before
        if max_jobs is not None and done >= max_jobs:
            break
        if ctx.jobs_done == before:
            ctx.stop.wait(0.25)
    return done


def run_worker(
    settings: Settings,
    redis,
    *,
    stop: threading.Event | None = None,
    max_jobs: int | None = None,
    device: str | None = None,
    preload: bool = True,
    name: str | None = None,
    queues: tuple[str, ...] | None = None,
) -> int:
    """Work until ``stop`` is set or ``max_jobs`` jobs ran (then the process recycles). Returns jobs run.

    ``queues``: the RQ queues to serve, taken from in that order (default :func:`default_queues`). A
    worker that serves only the preparation queue loads no model."""
    from service.domain.webhooks_sender import WebhookSender

    stop = stop or threading.Event()
    ctx = _make_context(settings, redis, stop, device, name, queues)
    register(ctx)
    with contextlib.suppress(Exception):  # what killed workers left on this host goes first
        left = sweep_leftovers(ctx.storage)
        if any(left.values()):
            log.info("removed what killed processes left: %s", left)
    from PIL import Image

    Image.MAX_IMAGE_PIXELS = settings.max_image_pixels  # Pillow's own bomb check, at the same cap
    loaded = threading.Event()
    beat_stop, beat_store = _start_heartbeat(ctx, redis, loaded)
    sender = WebhookSender(redis, settings)
    sender.start()
    try:
        _load_model(ctx, preload)
        loaded.set()
        heartbeat(ctx, True)
        rq_queues = [rq_queue(redis, q) for q in ctx.queues]  # RQ takes from the first with work
        worker = ThreadSafeWorker(rq_queues, connection=redis, serializer=JSONSerializer, name=ctx.name)
        return _work_loop(ctx, worker, max_jobs)
    finally:
        beat_stop.set()
        sender.stop()
        beat_store.drop_worker(ctx.name)
        unregister()
