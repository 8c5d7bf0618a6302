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
from dataclasses import dataclass, field

from rq.serializers import JSONSerializer
from rq.timeouts import BaseDeathPenalty
from rq.worker import SimpleWorker

from service.domain.queue import reap_lost_jobs, rq_queue
from service.domain.scratch import sweep_leftovers
from service.domain.settings import Settings
from service.domain.storage import open_storage
from service.domain.store import JobStore

log = logging.getLogger("meshtex.worker")
REDIS_BACKOFF_S = (0.25, 0.5, 1.0, 2.0, 5.0, 10.0)


def _redis_errors() -> tuple[type[Exception], ...]:
    from redis.exceptions import BusyLoadingError
    from redis.exceptions import ConnectionError as RedisConnectionError
    from redis.exceptions import TimeoutError as RedisTimeoutError

    return (RedisConnectionError, RedisTimeoutError, BusyLoadingError)


def wait_for_redis(call, stop: threading.Event | None, what: str):
    """Run ``call()`` until Redis answers: a Redis that is down or restarting pauses the job, with
    backoff, instead of failing or losing it."""
    errors = _redis_errors()
    for attempt in range(1_000_000):
        try:
            return call()
        except errors as exc:
            delay = REDIS_BACKOFF_S[min(attempt, len(REDIS_BACKOFF_S) - 1)]
            if attempt in (0, 5) or attempt % 30 == 0:
                log.warning("redis unavailable (%s: %s); retrying in %.2f s", what, exc, delay)
            if stop is not None and stop.is_set() and attempt > len(REDIS_BACKOFF_S):
                raise
            time.sleep(delay)
    raise RuntimeError("unreachable")


class PatientRedis:
    """The worker's Redis client for its job records: every command, pipeline and script waits for
    Redis to come back instead of raising (RQ keeps the plain client)."""

    def __init__(self, inner, stop: threading.Event | None = None) -> None:
        self._inner, self._stop = inner, stop

    def __getattr__(self, name):
        attr = getattr(self._inner, name)
        if not callable(attr):
            return attr

        def call(*args, **kwargs):
            return wait_for_redis(lambda: attr(*args, **kwargs), self._stop, name)

        return call

    def pipeline(self, *args, **kwargs):
        return _PatientPipeline(self, args, kwargs)

    def register_script(self, script: str):
        inner = self._inner.register_script(script)

        def run(*args, **kwargs):
            return wait_for_redis(lambda: inner(*args, **kwargs), self._stop, "script")

        return run


class _PatientPipeline:
    """Records its commands and replays them on a fresh pipeline when Redis was away."""

    def __init__(self, owner: PatientRedis, args, kwargs) -> None:
        self._owner, self._args, self._kwargs, self._calls = owner, args, kwargs, []

    def __getattr__(self, name):
        def record(*args, **kwargs):
            self._calls.append((name, args, kwargs))
            return self

        return record

    def execute(self):
        def run():
            pipe = self._owner._inner.pipeline(*self._args, **self._kwargs)
            for name, args, kwargs in self._calls:
                getattr(pipe, name)(*args, **kwargs)
            return pipe.execute()

        return wait_for_redis(run, self._owner._stop, "pipeline")


class CooperativeTimeout(BaseDeathPenalty):
    """No alarm signal (it would need the main thread): jobs enforce their time limit themselves, in
    the cancel check they pass to the engine at every step."""

    def setup_death_penalty(self) -> None:
        return None

    def cancel_death_penalty(self) -> None:
        return None


class ThreadSafeWorker(SimpleWorker):
    """SimpleWorker runs jobs in-process; this one also leaves signal handling to its owner and uses no
    alarm, so that ``work()`` may run outside the main thread."""

    death_penalty_class = CooperativeTimeout

    def _install_signal_handlers(self) -> None:
        return None


@dataclass
class WorkerContext:
    """What a job needs from its worker: settings, Redis, storage, the GL context and loaded models."""

    settings: Settings
    redis: object
    store: JobStore
    storage: object
    name: str
    device: str
    glctx: object = None
    backends: dict = field(default_factory=dict)
    current_job: str | None = None
    jobs_done: int = 0
    stop: threading.Event = field(default_factory=threading.Event)
    shutdown_deadline: float | None = None
    lock: threading.Lock = field(default_factory=threading.Lock)
    # the RQ queues it serves, in the order it takes from them; "gpu" (model work, maybe preparation
    # too when idle) or "prep" (preparation only: no model is loaded)
    queues: tuple[str, ...] = ()
    role: str = "gpu"

    def gl(self):
        """The worker's GL context, opened on the EGL device of its torch device's GPU."""
        if self.glctx is None:
            from engine.raster import GLContext

            self.glctx = GLContext.create(device=self.device)
        return self.glctx

    def default_quality(self, model: str) -> str:
        """The preset of jobs that name none (``MESHTEX_DEFAULT_QUALITY``; auto: draft for tiny)."""
        configured = self.settings.default_quality
        if configured != "auto":
            return configured
        return "draft" if model == "tiny" else "standard"

    def resolve_model(self, name: str, *, for_fleet: bool = False) -> str:
        """The model ``auto`` means: ``MESHTEX_DEFAULT_MODEL``, else sd2-depth where its weights are.
        ``for_fleet`` (a preparation step, which runs no model): where a live model worker has them."""
        if name != "auto":
            return name
        configured = self.settings.default_model
        if configured != "auto":
            return configured
        if self.sd2_available():
            return "sd2-depth"
        if for_fleet:
            workers = self.store.live_workers()
            if any((w.get("models") or {}).get("sd2-depth") for w in workers if w.get("role") != "prep"):
                return "sd2-depth"
        return "tiny"

    def sd2_available(self) -> bool:
        from engine.backends.sd2 import ModelNotFoundError, find_sd2_depth

        try:
            find_sd2_depth(self.settings.model_path)
            return True
        except ModelNotFoundError:
            return False

    def backend(self, name: str):
        """A resident backend (loaded once per worker); the oracle is built per job by the task."""
        with self.lock:
            if name not in self.backends:
                from engine.backends import load_backend

                if name == "tiny":
                    log.warning(
                        "using the 'tiny' model: it makes noise, not textures (no SD2-depth weights here)"
                    )
                self.backends[name] = load_backend(
                    name, device=self.device, model_path=self.settings.model_path
                )
            return self.backends[name]

    def memory_budget(self, device):
        """A fresh budget for one job on ``device`` (``MESHTEX_MEMORY_BUDGET``; auto: the device's
        default), measured with that device's probe."""
        from engine.chunks import MemoryBudget

        return MemoryBudget.for_device(device, self.settings.memory_budget)

    def images_backend(self, name: str):
        """The resident backend for Alg. 1 and its warnings: a text-to-image SD 2.x model when there is
        one (else sd2-depth, warned), the tiny text-to-image model for ``tiny``."""
        key = f"images:{name}"
        with self.lock:
            if key not in self.backends:
                from engine.backends import load_images_backend

                self.backends[key] = load_images_backend(
                    name,
                    device=self.device,
                    model_path=self.settings.model_path,
                    t2i_model_path=self.settings.t2i_model_path,
                )
                for warning in self.backends[key][1]:
                    log.warning("%s", warning)
            return self.backends[key]


# one context per worker thread: RQ's SimpleWorker runs each job in the thread that dequeued it
_CONTEXTS: dict[int, WorkerContext] = {}


def current_context() -> WorkerContext:
    ctx = _CONTEXTS.get(threading.get_ident())
    if ctx is None:
        raise RuntimeError("worker.tasks.run_job runs inside a meshtex worker (no worker context is set)")
    return ctx


def contexts() -> list[WorkerContext]:
    """The workers running in this process (the SIGTERM handler sets their shutdown deadline)."""
    return list(_CONTEXTS.values())


def _pick_device(setting: str) -> str:
    if setting != "auto":
        return setting
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def describe_devices(ctx: WorkerContext) -> str:
    """Log (and return) the torch device and the GL renderer; a GPU worker whose rendering fell back to
    a CPU rasterizer says so loudly, because every job then renders on the CPU."""
    glctx = ctx.gl()
    torch_device = ctx.device
    if ctx.device.startswith("cuda"):
        import torch

        torch_device = f"{ctx.device} ({torch.cuda.get_device_name(torch.device(ctx.device))})"
    line = f"worker {ctx.name}: torch device {torch_device}; GL renderer {glctx.renderer} (EGL device "
    line += f"{glctx.device_index})"
    log.info("%s", line)
    if not glctx.on_requested_gpu:
        log.warning(
            "!!! worker %s runs its model on %s but renders on a CPU rasterizer (%s): jobs will be slow. "
            "Install the NVIDIA driver's EGL library (libnvidia-egl / libEGL_nvidia) on this host !!!",
            ctx.name,
            ctx.device,
            glctx.renderer,
        )
    return line


def heartbeat(ctx: WorkerContext, model_loaded: bool, store: JobStore | None = None) -> None:
    """Say this worker is alive (and refresh its current job's heartbeat_at) for worker_ttl_s. A
    preparation-only worker runs no model: it offers none."""
    prep_only = ctx.role == "prep"
    info = {
        "name": ctx.name,
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "device": ctx.device,
        "gl_renderer": ctx.glctx.renderer if ctx.glctx is not None else None,
        "model_loaded": model_loaded and not prep_only,
        "role": ctx.role,
        "queues": list(ctx.queues),
        "models": {
            "sd2-depth": not prep_only and ("sd2-depth" in ctx.backends or ctx.sd2_available()),
            "tiny": not prep_only,
            "oracle": not prep_only,
        },
        "current_job": ctx.current_job,
        "jobs_done": ctx.jobs_done,
        "at": time.time(),
    }
    (store or ctx.store).beat(ctx.name, info, ctx.settings.worker_ttl_s, ctx.current_job)


def default_queues(settings: Settings) -> tuple[str, ...]:
    """The model queue, then the preparation queue when ``MESHTEX_GPU_PREPARES_WHEN_IDLE`` is set."""
    if settings.prep_queue_name and settings.gpu_prepares_when_idle:
        return (settings.queue_name, settings.prep_queue_name)
    return (settings.queue_name,)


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
        device=device or _pick_device(settings.device),
        stop=stop,
        queues=tuple(queues or default_queues(settings)),
    )
    ctx.role = "prep" if settings.prep_queue_name and ctx.queues == (settings.prep_queue_name,) else "gpu"
    if not ctx.queues or any(q not in (settings.queue_name, settings.prep_queue_name) for q in ctx.queues):
        raise ValueError(
            f"queues must name {settings.queue_name!r} or the preparation queue "
            f"{settings.prep_queue_name!r} (MESHTEX_PREP_QUEUE_NAME), got {list(ctx.queues)}"
        )
    _CONTEXTS[threading.get_ident()] = ctx
    with contextlib.suppress(Exception):  # what killed workers left on this host goes first
        left = sweep_leftovers(ctx.storage)
        if any(left.values()):
            log.info("removed what killed processes left: %s", left)
    from PIL import Image

    Image.MAX_IMAGE_PIXELS = settings.max_image_pixels  # Pillow's own bomb check, at the same cap
    loaded = threading.Event()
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
    sender = WebhookSender(redis, settings)
    sender.start()
    try:
        if settings.deterministic:
            from engine.backends import deterministic_cuda

            deterministic_cuda(ctx.device)
        describe_devices(ctx)
        model = ctx.resolve_model("auto")
        if preload and ctx.role != "prep":
            ctx.backend(model)
        quality = ctx.default_quality(model)
        if ctx.role == "prep":
            log.warning("worker %s: preparation only (queue %s), no model", ctx.name, ctx.queues[0])
        else:
            log.warning(
                "worker %s: model %s; texture jobs that name no quality run the %r preset%s",
                ctx.name,
                model,
                quality,
                " (the tiny model makes noise, not textures: draft keeps a first job to seconds)"
                if model == "tiny" and quality == "draft"
                else "",
            )
        loaded.set()
        heartbeat(ctx, True)
        rq_queues = [rq_queue(redis, q) for q in ctx.queues]  # RQ takes from the first with work
        worker = ThreadSafeWorker(rq_queues, connection=redis, serializer=JSONSerializer, name=ctx.name)
        done = 0
        failures = 0
        while not ctx.stop.is_set():
            before = ctx.jobs_done
            try:
                reap_lost_jobs(
                    store, settings.queue_name, settings.max_attempts, stale_s=settings.reap_stale_s
                )
                worker.work(burst=True, max_jobs=1, logging_level="WARNING")
                failures = 0
            except _redis_errors() as exc:  # Redis is down or restarting: wait, then go on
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
    finally:
        beat_stop.set()
        sender.stop()
        beat_store.drop_worker(ctx.name)
        _CONTEXTS.pop(threading.get_ident(), None)
