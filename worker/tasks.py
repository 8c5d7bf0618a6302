"""The job function RQ runs (by dotted path, with the job id only): input from storage, the engine
with progress and a cancel check, outputs to storage, status and events in the job's record."""

from __future__ import annotations

import contextlib
import logging
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from service.domain.queue import end_job, enqueue_or_fail, queue_of
from service.domain.storage import StorageError, StorageUnavailable
from service.domain.store import now
from worker.context import WorkerContext, current_context
from worker.progress import Reporter, notify

log = logging.getLogger("meshtex.worker")


class _Requeue(Exception):
    """The worker is shutting down; put the job back."""


class _Lost(Exception):
    """The job is no longer this worker's (deleted, or requeued by the reaper): stop quietly."""


class _Prepared(Exception):
    """The preparation step is done and stored: hand the job to the model queue."""

    def __init__(self, model: str, quality: str) -> None:
        super().__init__(model)
        self.model, self.quality = model, quality


def prepared_key(job_id: str) -> str:
    """Where a job's prepared result lives (under the job's prefix, so it goes with the job)."""
    return f"jobs/{job_id}/prep/prepared.npz"


def _current_rq_id() -> str | None:
    from rq import get_current_job

    job = get_current_job()
    return None if job is None else job.id


def _claim(ctx: WorkerContext, rec: dict, step: str, attempts: int) -> dict:
    """The fields a worker writes as it takes a queued job: itself, the attempt, the start time and the
    progress it starts from."""
    claim = {
        "worker": ctx.name,
        "heartbeat_at": now(),
        "attempts": attempts,
        # the whole job's fraction goes on from where an earlier step or attempt left it
        "progress": {
            "stage": "load",
            "step": 0,
            "total": 0,
            "fraction": float((rec.get("progress") or {}).get("fraction") or 0.0) if step == "gpu" else 0.0,
        },
    }
    claim["gpu_started_at" if step == "gpu" else "started_at"] = now()
    return claim


def _cancel_check(ctx: WorkerContext, job_id: str, deadline: float, reporter: Reporter) -> Callable[[], bool]:
    """The engine's cancel check: True on a cancel request or past ``deadline``; raises _Lost when the
    job is no longer this worker's and _Requeue past the shutdown deadline; waits while held."""
    store = ctx.store

    def should_cancel() -> bool:
        while True:
            status, worker, cancel = store.r.hmget(
                store.k_job(job_id), "status", "worker", "cancel_requested"
            )
            if status is None or status != b"running" or (worker or b"").decode() != ctx.name:
                raise _Lost()
            if ctx.shutdown_deadline is not None and time.time() > ctx.shutdown_deadline:
                raise _Requeue()
            if cancel is not None or time.monotonic() > deadline:
                return True
            if not held(ctx.settings.hold_file, reporter.stage):
                return False
            time.sleep(0.05)

    return should_cancel


def _succeed(ctx: WorkerContext, job_id: str, outputs: list[str], metrics: dict) -> str:
    """End the job as succeeded with its outputs; raises _Lost when it is no longer this worker's."""
    done = end_job(
        ctx.store,
        job_id,
        ["running"],
        "succeeded",
        owner_worker=ctx.name,
        artifacts=outputs,
        metrics=metrics,
        progress={"stage": "done", "step": 1, "total": 1, "fraction": 1.0, "eta_s": 0.0},
    )
    if not done:
        raise _Lost()
    _drop_prepared(ctx, job_id)
    return "succeeded"


def _on_lost(ctx: WorkerContext, job_id: str) -> str:
    """The job is no longer this worker's: when it was deleted while it ran, leave nothing behind."""
    if ctx.store.get(job_id) is None:  # deleted while it ran: leave nothing behind
        ctx.storage.delete_prefix(f"jobs/{job_id}")
    return "lost"


def _requeue_on_shutdown(ctx: WorkerContext, rec: dict, job_id: str, attempts: int, in_step: dict) -> str:
    """The worker is shutting down: put the job back in its queue, this attempt not counted."""
    store = ctx.store
    if store.transition(
        job_id,
        ["running"],
        "queued",
        owner_worker=ctx.name,
        worker="",
        attempts=attempts - 1,
        progress={"stage": "queued"},
    ):
        store.add_event(job_id, "log", {"message": "worker shutting down; requeued"})
        store.add_event(job_id, "status", {"status": "queued", **in_step})
        enqueue_or_fail(store, queue_of(rec, ctx.settings.queue_name), job_id)
    return "requeued"


def _on_storage_unavailable(
    ctx: WorkerContext, rec: dict, job_id: str, attempts: int, in_step: dict, exc: StorageUnavailable
) -> str:
    """The object store is down: requeue the job after a backoff while attempts remain, else fail it."""
    store = ctx.store
    if attempts < ctx.settings.max_attempts and store.transition(
        job_id, ["running"], "queued", owner_worker=ctx.name, worker="", progress={"stage": "queued"}
    ):
        log.warning("job %s: object store unavailable (attempt %d); retrying: %s", job_id, attempts, exc)
        store.add_event(job_id, "log", {"message": "the object store is unavailable; the job will retry"})
        store.add_event(job_id, "status", {"status": "queued", **in_step})
        ctx.stop.wait(ctx.settings.storage_retry_s * attempts)
        enqueue_or_fail(store, queue_of(rec, ctx.settings.queue_name), job_id)
        return "requeued"
    error = {"code": "storage_error", "message": f"the object store failed {attempts} times: {exc}"[:500]}
    if end_job(store, job_id, ["running"], "failed", error, owner_worker=ctx.name):
        _drop_prepared(ctx, job_id)
    return "failed"


def _on_failure(ctx: WorkerContext, job_id: str, exc: Exception, deadline: float) -> str:
    """End the job in the terminal status ``exc`` stands for (canceled, timed out or failed, with a
    code). Call it while ``exc`` is being handled (an internal error is logged with its traceback)."""
    store = ctx.store
    status, error = _classify(
        exc,
        store.r.hget(store.k_job(job_id), "cancel_requested") is not None,
        time.monotonic() > deadline,
    )
    if status == "failed" and error["code"] == "internal_error":
        log.exception("job %s failed", job_id)
    if end_job(store, job_id, ["running"], status, error, owner_worker=ctx.name):
        _drop_prepared(ctx, job_id)
        _drop_input(ctx, job_id)
        with contextlib.suppress(Exception):
            rec = store.get(job_id) or {}
            store.drop_usage(rec.get("owner", ""), job_id, int(rec.get("input_bytes") or 0))
    elif store.get(job_id) is None:
        ctx.storage.delete_prefix(f"jobs/{job_id}")
    return status


def run_job(job_id: str) -> str:
    """Run one job to a terminal status (or back to the queue on shutdown). Never raises for bad input."""
    ctx = current_context()
    store = ctx.store
    rec = store.get(job_id)
    if rec is None or rec["status"] != "queued":
        return "skipped"
    # "prep": the preparation step (then handed to the model queue); "gpu": the model step of a
    # prepared job; "all": both in one go (no preparation queue)
    step = rec.get("step") or "all"
    if ctx.role == "prep" and step != "prep":  # a model step is never a preparation worker's
        return "skipped"
    attempts = rec["attempts"] + 1
    prep_s = float(rec.get("prep_seconds") or 0.0) if step == "gpu" else 0.0
    claim = _claim(ctx, rec, step, attempts)
    # only the record's current RQ entry runs it: a stale entry (one the reaper or a handoff replaced)
    # is skipped, so no step runs twice
    rid = _current_rq_id()
    guard = ("rq_id", rid) if rid is not None else None
    if not store.transition(job_id, ["queued"], "running", guard=guard, **claim):
        return "skipped"
    ctx.current_job = job_id
    in_step = {} if step == "all" else {"step": step}  # events name the step where there are two
    store.add_event(
        job_id, "status", {"status": "running", "worker": ctx.name, "attempt": attempts, **in_step}
    )
    view = {**rec, **claim, "status": "running"}  # the record as the claim left it
    notify(ctx, view, "status")
    started = time.monotonic()
    log.info("job %s started: key %s, step %s, attempt %d", job_id, rec.get("owner"), step, attempts)
    # the time limit covers both steps (the queue wait between them aside)
    deadline = started + ctx.settings.job_timeout_s - prep_s
    reporter = Reporter(ctx, view, started - prep_s)
    if step == "gpu":  # the whole job's fraction goes on from where the preparation left it
        reporter.floor = float((rec.get("progress") or {}).get("fraction") or 0.0)
    should_cancel = _cancel_check(ctx, job_id, deadline, reporter)
    outcome = "failed"
    try:
        outputs, metrics = _execute(ctx, rec, reporter, should_cancel, step)
        outcome = _succeed(ctx, job_id, outputs, metrics)
    except _Prepared as handed:
        outcome = _hand_off(ctx, rec, attempts, time.monotonic() - started, handed, reporter.floor)
    except _Lost:
        outcome = _on_lost(ctx, job_id)
    except _Requeue:
        outcome = _requeue_on_shutdown(ctx, rec, job_id, attempts, in_step)
    except StorageUnavailable as exc:  # the store is down: the job waits and runs again, not lost
        outcome = _on_storage_unavailable(ctx, rec, job_id, attempts, in_step, exc)
    except Exception as exc:  # every failure ends in a terminal status with a code
        outcome = _on_failure(ctx, job_id, exc, deadline)
    finally:
        ctx.current_job = None
        ctx.jobs_done += 1
        log_end(ctx, job_id, rec.get("owner"), outcome, time.monotonic() - started)
        with contextlib.suppress(Exception):  # best effort: the job's outcome is already decided
            ctx.release_memory()
    return outcome


def log_end(ctx: WorkerContext, job_id: str, owner: str | None, outcome: str, seconds: float) -> None:
    """The service log's line for a job's step ending: its outcome, seconds and error code."""
    code = None
    if outcome in ("failed", "canceled"):
        with contextlib.suppress(Exception):
            code = ((ctx.store.get(job_id) or {}).get("error") or {}).get("code")
    level = logging.WARNING if outcome == "failed" else logging.INFO
    log.log(
        level,
        "job %s %s in %.1f s: key %s%s",
        job_id,
        outcome,
        seconds,
        owner,
        f", code {code}" if code else "",
    )


def _drop_prepared(ctx: WorkerContext, job_id: str) -> None:
    """A finished job keeps no prepared files (only its inputs and outputs)."""
    with contextlib.suppress(Exception):
        ctx.storage.delete_prefix(f"jobs/{job_id}/prep")


def _drop_input(ctx: WorkerContext, job_id: str) -> None:
    """A job that failed or was canceled keeps no upload either: nothing will read it again, and it
    would count against the store for the record's whole life."""
    with contextlib.suppress(Exception):
        ctx.storage.delete_prefix(f"jobs/{job_id}/input")


def _hand_off(
    ctx: WorkerContext, rec: dict, attempts: int, seconds: float, handed: _Prepared, fraction: float
) -> str:
    """The preparation is stored: queue the job's model step (one transition, then the RQ entry)."""
    store, job_id = ctx.store, rec["id"]
    if store.r.hget(store.k_job(job_id), "cancel_requested") is not None:
        error = {"code": "canceled", "message": "canceled while it was prepared"}
        if end_job(store, job_id, ["running"], "canceled", error, owner_worker=ctx.name):
            _drop_prepared(ctx, job_id)
        return "canceled"
    queue = ctx.settings.queue_name
    if not store.transition(
        job_id,
        ["running"],
        "queued",
        owner_worker=ctx.name,
        step="gpu",
        worker="",
        attempts=0,
        prep_attempts=attempts,
        prep_seconds=round(seconds, 3),
        prep_worker=ctx.name,
        prepared_key=prepared_key(job_id),
        resolved_model=handed.model,
        resolved_quality=handed.quality,
        queue=queue,
        progress={"stage": "queued", "fraction": round(fraction, 4)},
    ):
        return "lost"
    store.add_event(job_id, "status", {"status": "queued", "step": "gpu", "prepared_by": ctx.name})
    enqueue_or_fail(store, queue, job_id)
    return "prepared"


def on_rq_failure(job, connection, type, value, traceback) -> None:
    """RQ could not run the job function at all: never leave the record queued or running. Only for
    the record's current RQ job (an old, requeued RQ id is not this attempt); worker loss is the
    reaper's business."""
    from rq.exceptions import AbandonedJobError

    ctx = current_context()
    job_id = job.args[0] if job.args else None
    if not job_id or isinstance(value, AbandonedJobError):
        return
    rec = ctx.store.get(job_id)
    if rec is None or rec.get("rq_id") != job.id:
        return
    error = {"code": "internal_error", "message": f"the worker could not run the job: {value}"[:500]}
    end_job(ctx.store, job_id, ["queued", "running"], "failed", error)


def _classify(exc: Exception, cancel_requested: bool, timed_out: bool) -> tuple[str, dict]:
    from engine.errors import CanceledError, EngineError

    if isinstance(exc, CanceledError):
        if timed_out and not cancel_requested:
            return "failed", {"code": "job_timeout", "message": "the job ran past its time limit"}
        return "canceled", {"code": "canceled", "message": "canceled while running"}
    if isinstance(exc, EngineError):
        return "failed", {"code": exc.code, "message": exc.message}
    if isinstance(exc, StorageError):
        return "failed", {"code": "storage_error", "message": f"the object store failed: {exc}"[:500]}
    return "failed", {"code": "internal_error", "message": f"{type(exc).__name__}: {exc}"[:500]}


def held(hold_file: str, stage: str | None) -> bool:
    """Whether the testing hook ``MESHTEX_HOLD_FILE`` holds a job in ``stage`` now (see Settings)."""
    if not hold_file:
        return False
    try:
        wanted = {s.strip() for s in Path(hold_file).read_text().split(",")} - {""}
    except OSError:  # no file: no hold
        return False
    return not wanted or stage in wanted


def _execute(
    ctx: WorkerContext, rec: dict, report: Reporter, should_cancel, step: str = "all"
) -> tuple[list[str], dict]:
    from engine.io.mesh import load_mesh
    from engine.pipeline.references import ReferenceMisaligned

    job_id, params = rec["id"], dict(rec["params"])
    report("load", 0, 1)
    out_prefix = f"jobs/{job_id}/out"
    from service.domain.scratch import scratch_prefix

    with tempfile.TemporaryDirectory(prefix=scratch_prefix("job")) as tmp:
        if rec["kind"] == "images":
            names, metrics = _images(ctx, rec, params, Path(tmp), report, should_cancel)
        else:
            # the input comes down to this job's scratch directory, which goes on every path
            mesh_path = Path(tmp) / "input" / (rec.get("input_name") or "mesh.bin")
            mesh_path.parent.mkdir()
            ctx.storage.get_file(rec["input_key"], mesh_path)
            # the preparation reads the geometry alone, as the API's validation does: a job's images are
            # decoded once, by the step that uses them, each under the pixel caps and (a JPEG) its
            # scan count checked on its bytes before the decode
            mesh = load_mesh(mesh_path, limits=ctx.settings.mesh_limits(textures=step != "prep"))
            if should_cancel():  # the load is bounded by those limits; the deadline is checked after it
                from engine.errors import CanceledError

                raise CanceledError("the job was canceled")
            try:
                names, metrics = _texture(ctx, rec, params, mesh, Path(tmp), report, should_cancel, step)
            except ReferenceMisaligned:  # the failed job keeps the picture of what did not fit
                overlap = Path(tmp) / "reference_overlap.png"
                if overlap.is_file():
                    ctx.storage.put_file(f"{out_prefix}/{overlap.name}", overlap)
                    ctx.store.update(job_id, artifacts=[overlap.name])
                raise
        try:
            for name in names:
                ctx.storage.put_file(f"{out_prefix}/{name}", Path(tmp) / name)
            stored = sum((Path(tmp) / name).stat().st_size for name in names)
            ctx.store.add_usage(rec["owner"], job_id, float(rec["created_at"]), stored)
        except BaseException:
            with contextlib.suppress(Exception):  # nothing of a failed attempt stays in the store
                ctx.storage.delete_prefix(out_prefix)
            raise
    report.finish()
    return list(names), metrics


def _references(ctx: WorkerContext, rec: dict, tmp: Path) -> dict[str, bytes]:
    """The job's concept art from the store, by the name params.references gives each (checked at
    upload; each within the upload limit here too)."""
    out = {}
    for i, (name, key) in enumerate(sorted((rec.get("reference_keys") or {}).items())):
        path = tmp / f"reference-{i}"
        ctx.storage.get_file(key, path)
        if path.stat().st_size > ctx.settings.max_upload_bytes:
            raise ValueError(f"reference {name!r} is over the upload limit")
        out[name] = path.read_bytes()
    return out


def _texture(ctx, rec, params, mesh, tmp: Path, report, should_cancel, step: str = "all"):
    from engine.backends.loading import check_scheduler
    from engine.costs import stage_work
    from engine.params import TextureParams
    from engine.pipeline.context import JobContext
    from engine.pipeline.job import run_texture_job
    from engine.pipeline.prepare import prepare, save_prepared

    # the model step decides "auto" itself (the preparation's guess from the live workers may be stale;
    # a preset that then differs in what the preparation used makes the model step prepare again)
    model = ctx.resolve_model(params.pop("model", "auto"), for_fleet=step == "prep")
    params["quality"] = params.get("quality") or ctx.default_quality(model)
    tp = TextureParams(**params, uv_budget_s=ctx.settings.uv_budget_s)
    work = stage_work(tp)
    if step == "gpu":
        work["uv"] = 0.0  # done by the preparation
    report.plan(model, work)
    key, path = prepared_key(rec["id"]), tmp / "prepared.npz"
    check_scheduler(model, tp.scheduler)
    if step == "prep":
        # a worker killed after storing it, before the handoff, left it: hand that one off
        if _stored_prepared(ctx, rec, key, path, tp, mesh) is None:
            prepared = prepare(mesh, tp, glctx=ctx.gl(), progress=report, should_cancel=should_cancel)
            save_prepared(prepared, path)
            report("uv", 1, 1)
            if should_cancel():  # a cancel during a preparation too quick to poll: before it is stored
                from engine.errors import CanceledError

                raise CanceledError("the job was canceled")
            ctx.storage.put_file(key, path)
        report.end_stage()
        raise _Prepared(model, tp.quality)
    prepared = _stored_prepared(ctx, rec, key, path, tp, mesh) if step == "gpu" else None
    if step == "gpu" and prepared is None:
        log.warning("job %s: its prepared result is gone or does not fit; preparing here", rec["id"])
    # the oracle's reference is the job's own mesh; a resident model gets the job's own scheduler
    backend = ctx.job_backend(model, tp.scheduler, mesh)
    job = JobContext.create(
        backend, ctx.gl(), tp, memory_budget=ctx.settings.memory_budget, progress=report,
        should_cancel=should_cancel,
    )  # fmt: skip
    result, manifest = run_texture_job(
        mesh,
        job,
        out_dir=tmp,
        mesh_name=rec.get("input_name") or "mesh",
        prepared=prepared,
        references=_references(ctx, rec, tmp),
        max_image_pixels=ctx.settings.max_image_pixels,
    )
    written = manifest["artifacts"]
    metrics = {k: v for k, v in result.metrics.items() if k != "views"}
    metrics["seconds"] = dict(result.timings)
    metrics["quality"] = tp.quality
    if step == "gpu":
        metrics["prepared"] = {
            "by": rec.get("prep_worker"),
            "seconds": rec.get("prep_seconds"),
            "reused": prepared is not None,
        }
    return tuple(written), metrics


def _stored_prepared(ctx, rec: dict, key: str, path: Path, tp, mesh):
    """The job's stored preparation when there is one that fits this input and these parameters."""
    from engine.pipeline.prepare import PreparedMismatch, load_prepared

    try:
        if not ctx.storage.exists(key):
            return None
        ctx.storage.get_file(key, path)
        prepared = load_prepared(path, tp)
        prepared.target(mesh)  # the counts match this input
        return prepared
    except StorageUnavailable:
        raise
    except (PreparedMismatch, StorageError) as exc:
        log.warning("job %s: the stored preparation is not usable: %s", rec["id"], exc)
        return None


def _images(ctx, rec, params, tmp: Path, report, should_cancel):
    """An images job: the resident backend, the mask from the store (else the centred square), then
    the engine's images job into ``tmp``."""
    from engine.params import ImagesParams
    from engine.pipeline.images_job import read_mask, run_images_job

    model = ctx.resolve_model(params.pop("model", "auto"))
    ip = ImagesParams(**params)
    backend, warnings = ctx.images_backend(model)
    mp = ip.resolution * ip.resolution / 1e6
    report.plan(model, {"load": 1.0, "diffuse": ip.steps * len(ip.prompts) * mp, "export": 1.0})
    mask = None
    if rec.get("input_key"):
        mask_path = tmp / "mask.bin"
        ctx.storage.get_file(rec["input_key"], mask_path)
        mask = read_mask(mask_path, ip.resolution)
    job = run_images_job(
        backend,
        ip,
        out_dir=tmp,
        mask=mask,
        memory_budget=ctx.settings.memory_budget,
        progress=report,
        should_cancel=should_cancel,
        manifest={"params": rec["params"], "warnings": warnings},  # the parameters as submitted
    )
    return job.artifacts, {"images": len(job.images), "warnings": job.warnings}
