"""What a job needs from its worker: the settings, Redis, storage, the GL context and the resident
models (:class:`WorkerContext`, the model cache), and the registry of the workers in this process."""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass, field

from service.domain.settings import Settings
from service.domain.store import JobStore

log = logging.getLogger("meshtex.worker")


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
    resident_bytes: int = 0  # in use on the device between jobs, last measured (memory_room)
    _room_budget: object = None  # one budget (its probe) for the heartbeat's and release_memory's reads

    def gl(self):
        """The worker's GL context, opened on the EGL device of its torch device's GPU."""
        if self.glctx is None:
            from engine.geometry.raster import GLContext

            self.glctx = GLContext.create(device=self.device)
        return self.glctx

    def default_quality(self, model: str) -> str:
        """The preset of jobs that name none (``MESHTEX_DEFAULT_QUALITY``; auto: the model's own, e.g.
        draft for a model that makes noise)."""
        from engine.registry import default_quality

        return default_quality(model, self.settings.default_quality)

    def resolve_model(self, name: str, *, for_fleet: bool = False) -> str:
        """The model ``auto`` means: ``MESHTEX_DEFAULT_MODEL``, else the first of the registry's auto
        candidates whose weights are here (the last needs none). ``for_fleet`` (a preparation step,
        which runs no model): or whose weights a live model worker has."""
        from engine.registry import AUTO, auto_candidates

        if name != AUTO:
            return name
        configured = self.settings.default_model
        if configured != AUTO:
            return configured
        candidates = auto_candidates()
        workers = self.store.live_workers() if for_fleet else []
        for spec in candidates[:-1]:
            if self.has_weights(spec.name) or any(
                (w.get("models") or {}).get(spec.name) for w in workers if w.get("role") != "prep"
            ):
                return spec.name
        return candidates[-1].name

    def has_weights(self, name: str) -> bool:
        """Whether backend ``name`` can load on this host (its weights found, or it needs none)."""
        from engine.backends.loading import has_weights
        from engine.registry import backend_spec

        return has_weights(backend_spec(name), self.settings.model_path)

    def models(self) -> dict[str, bool]:
        """What this worker runs, by backend name, for its heartbeat: a preparation worker none."""
        from engine.registry import BACKENDS

        if self.role == "prep":
            return dict.fromkeys(BACKENDS, False)
        return {name: name in self.backends or self.has_weights(name) for name in BACKENDS}

    def backend(self, name: str):
        """A resident backend (loaded once per worker)."""
        with self.lock:
            if name not in self.backends:
                from engine.backends.loading import load_backend
                from engine.registry import backend_spec

                spec = backend_spec(name)
                if spec.warning:
                    log.warning("using the %r model: %s", name, spec.warning)
                self.backends[name] = load_backend(
                    name, device=self.device, model_path=self.settings.model_path
                )
            return self.backends[name]

    def job_backend(self, name: str, scheduler: str, mesh):
        """The backend of one texture job: a backend that paints a reference (the oracle) built on the
        job's own ``mesh``, else the resident one given the job's ``scheduler``. Raises
        :class:`engine.errors.ParamError` for a scheduler the backend does not run."""
        from engine.backends.loading import check_scheduler, load_backend, with_scheduler
        from engine.registry import backend_spec

        check_scheduler(name, scheduler)
        if backend_spec(name).reference:
            return load_backend(name, device=self.device, scheduler=scheduler, reference=mesh)
        return with_scheduler(self.backend(name), scheduler)

    def memory_budget(self, device):
        """A fresh budget for one job on ``device`` (``MESHTEX_MEMORY_BUDGET``; auto: the device's
        default), measured with that device's probe."""
        from engine.chunks import MemoryBudget

        return MemoryBudget.for_device(device, self.settings.memory_budget)

    def memory_room(self) -> dict | None:
        """This worker's job memory budget and what is resident on its device between jobs (bytes,
        :func:`engine.chunks.resident_bytes`), for the heartbeat: the API refuses at submit a job
        whose estimate cannot fit (``over_memory_budget``). None for a preparation worker."""
        if self.role == "prep":
            return None
        from engine.chunks import resident_bytes

        budget = self._standing_budget()
        if self.current_job is None:
            self.resident_bytes = resident_bytes(budget)
        return {"budget_bytes": budget.limit, "resident_bytes": self.resident_bytes}

    def _standing_budget(self):
        """The budget of this worker's device, made once (a heartbeat reads it twice a second)."""
        if self._room_budget is None:
            self._room_budget = self.memory_budget(self.device)
        return self._room_budget

    def release_memory(self) -> None:
        """After a job: collect its garbage and hand freed memory back (glibc's heap on the CPU,
        torch's cache on CUDA), so that what the next job finds resident is the models, not the last
        job's peak."""
        if self.role == "prep":
            return
        import gc

        gc.collect()
        budget = self._standing_budget()
        budget.probe.settle()
        if budget.device.type == "cuda":
            import torch

            torch.cuda.empty_cache()

    def images_backend(self, name: str):
        """The resident backend for Alg. 1 and its warnings (the registry's images loader of ``name``:
        e.g. a text-to-image model where the depth model's family has one)."""
        key = f"images:{name}"
        with self.lock:
            if key not in self.backends:
                from engine.backends.loading import load_images_backend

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


def register(ctx: WorkerContext) -> None:
    """Make ``ctx`` the worker of the calling thread (what :func:`current_context` returns there)."""
    _CONTEXTS[threading.get_ident()] = ctx


def unregister() -> None:
    """The calling thread runs no worker any more."""
    _CONTEXTS.pop(threading.get_ident(), None)


def current_context() -> WorkerContext:
    ctx = _CONTEXTS.get(threading.get_ident())
    if ctx is None:
        raise RuntimeError("worker.tasks.run_job runs inside a meshtex worker (no worker context is set)")
    return ctx


def contexts() -> list[WorkerContext]:
    """The workers running in this process (the SIGTERM handler sets their shutdown deadline)."""
    return list(_CONTEXTS.values())


def pick_device(setting: str) -> str:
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
