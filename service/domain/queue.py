"""Queueing through RQ: a dotted path and the job id, JSON-serialized; nothing else travels."""

from __future__ import annotations

import uuid

# imported here, not in the functions: the reaper thread and a worker thread importing rq lazily at
# the same time can meet its modules half-initialized (rq's own import cycle)
from rq import Callback, Queue
from rq.exceptions import NoSuchJobError
from rq.intermediate_queue import IntermediateQueue
from rq.job import Job, JobStatus
from rq.serializers import JSONSerializer

from service.domain.settings import Settings, get_settings
from service.domain.store import JobStore, now
from service.domain.webhooks_sender import queue_delivery

JOB_FUNCTION = "worker.tasks.run_job"
FAILURE_CALLBACK = "worker.tasks.on_rq_failure"


def _setting(name: str) -> float:
    """A margin for a caller that passes none: this process's ``MESHTEX_*`` setting, else its default."""
    try:
        return getattr(get_settings(), name)
    except Exception:  # settings that do not validate stop the process elsewhere; keep the default here
        return Settings.model_fields[name].default


def rq_queue(redis, name: str):
    return Queue(name, connection=redis, serializer=JSONSerializer)


def rq_job_id(job_id: str) -> str:
    """A fresh RQ id for each enqueue of a job (a requeue never reuses an id RQ may still hold)."""
    return f"{job_id}_{uuid.uuid4().hex[:12]}"


# RQ's SimpleWorker sends no execution heartbeat; the time limit only keeps RQ's own cleanup from calling
# a long job abandoned (the job enforces job_timeout_s itself, cooperatively)
RQ_TIMEOUT_S = 7 * 24 * 3600


def queue_of(rec: dict, default: str) -> str:
    """The RQ queue a record's current step waits in (its ``queue`` field; older records: ``default``)."""
    return rec.get("queue") or default


def enqueue(redis, queue_name: str, job_id: str, rid: str | None = None) -> str:
    """Put the job on the RQ queue; RQ's own result expires quickly, the record is ours."""
    rid = rid or rq_job_id(job_id)
    rq_queue(redis, queue_name).enqueue_call(
        JOB_FUNCTION,
        args=(job_id,),
        job_id=rid,
        timeout=RQ_TIMEOUT_S,
        result_ttl=300,
        failure_ttl=3600,
        on_failure=Callback(FAILURE_CALLBACK),
    )
    return rid


def queue_position(redis, queue_name: str, rq_id: str) -> int | None:
    """0-based position in the queue, None when not queued."""
    pos = rq_queue(redis, queue_name).get_job_position(rq_id)
    return None if pos is None else int(pos)


def remove_from_queue(redis, queue_name: str, rq_id: str) -> None:
    rq_queue(redis, queue_name).remove(rq_id)


def _waiting(redis, queue_name: str) -> tuple[set[str], set[str]]:
    """RQ job ids in the queue, and in its intermediate list (taken by a worker, not yet started)."""
    q = rq_queue(redis, queue_name)

    def ids(key: str) -> set[str]:
        return {i.decode() if isinstance(i, bytes) else i for i in redis.lrange(key, 0, -1)}

    return ids(q.key), ids(q.intermediate_queue_key)


def _stuck_in_intermediate(redis, queue_name: str, rq_id: str, grace_s: float) -> bool:
    """Whether ``rq_id`` has sat in the queue's intermediate list for over ``grace_s``: a live worker
    moves what it takes on to its started registry at once, so one that stays was taken by a worker that
    died in between (RQ's own clean-up of the list runs only in a worker's maintenance, minutes apart).
    The first sighting is kept in RQ's own first-seen key; a stuck entry is taken off the list."""
    q = rq_queue(redis, queue_name)
    intermediate = IntermediateQueue(q.key, connection=redis)
    intermediate.set_first_seen(rq_id)
    first = intermediate.get_first_seen(rq_id)
    if first is None or now() - first.timestamp() <= grace_s:
        return False
    intermediate.remove(rq_id)
    redis.delete(intermediate.get_first_seen_key(rq_id))
    return True


def requeue_orphans(store: JobStore, queue_name: str, grace_s: float = 30.0) -> list[str]:
    """Queued records whose RQ job is gone (never enqueued, expired or evicted): enqueue them again.
    ``grace_s`` after the last enqueue keeps a job that a worker is just picking up out of it."""
    fixed = []
    waiting: dict[str, tuple[set[str], set[str]]] = {}  # per queue: read once a pass, when a record needs it
    for job_id in store.queued_ids():
        rec = store.get(job_id)
        if rec is None:
            store.r.srem(store.k_queued, job_id)
            continue
        if rec["status"] != "queued" or now() - float(rec.get("enqueued_at") or rec["created_at"]) < grace_s:
            continue
        rid = rec.get("rq_id")
        if rid:
            try:
                job = Job.fetch(rid, connection=store.r, serializer=JSONSerializer)
                state = job.get_status(refresh=False)
            except NoSuchJobError:
                job, state = None, None
            if state in (JobStatus.DEFERRED, JobStatus.SCHEDULED):
                continue
            if state == JobStatus.QUEUED:
                name = queue_of(rec, queue_name)
                if name not in waiting:
                    waiting[name] = _waiting(store.r, name)
                queued, taken = waiting[name]
                if rid in queued:
                    continue
                if rid in taken and not _stuck_in_intermediate(store.r, name, rid, grace_s):
                    continue
            # started by a worker that still beats: it is claiming the record right now. A worker killed
            # between taking the RQ job and claiming the record leaves it STARTED for good.
            if (
                state == JobStatus.STARTED
                and job.worker_name
                and store.r.exists(store.k_worker(job.worker_name))
            ):
                continue
        if not store.claim_once(f"orphan:{job_id}:{rid}"):
            continue
        store.add_event(job_id, "log", {"message": "its queue entry was lost; queued again"})
        if enqueue_or_fail(store, queue_of(rec, queue_name), job_id):
            fixed.append(job_id)
    return fixed


def reap_lost_jobs(
    store: JobStore, queue_name: str, max_attempts: int, *, stale_s: float | None = None
) -> list[str]:
    """Running jobs whose worker stopped sending heartbeats: requeue them a bounded number of times,
    then fail them with ``worker_lost``. Safe to run from several processes at once. A job counts as
    lost only when its worker's key is gone and its own ``heartbeat_at`` (else ``started_at``) is older
    than ``stale_s`` (``MESHTEX_REAP_STALE_S``): a Redis outage expires every worker key at once, and
    the job's beat, which its worker refreshes as soon as Redis is back, tells a live one apart."""
    if stale_s is None:
        stale_s = _setting("reap_stale_s")
    handled = requeue_orphans(store, queue_name)
    for job_id in store.running_ids():
        rec = store.get(job_id)
        if rec is None:
            store.r.srem(store.k_running, job_id)
            continue
        worker = rec.get("worker")
        if rec["status"] != "running" or (worker and store.r.exists(store.k_worker(worker))):
            continue
        last_beat = rec.get("heartbeat_at") or rec.get("started_at") or 0.0
        if now() - float(last_beat) < stale_s:
            continue
        if not store.claim_once(f"reap:{job_id}:{rec.get('step') or ''}:{rec['attempts']}"):
            continue
        if rec.get("cancel_requested"):
            error = {"code": "canceled", "message": "canceled while running (its worker was lost)"}
            if end_job(store, job_id, ["running"], "canceled", error):
                handled.append(job_id)
        elif rec["attempts"] < max_attempts:
            if store.transition(job_id, ["running"], "queued", worker="", progress={"stage": "queued"}):
                store.add_event(job_id, "log", {"message": f"worker {worker} was lost; requeued"})
                step = {"step": rec["step"]} if rec.get("step") else {}
                store.add_event(job_id, "status", {"status": "queued", **step})
                enqueue_or_fail(store, queue_of(rec, queue_name), job_id)
                handled.append(job_id)
        else:
            lost = f"the worker running this job was lost {rec['attempts']} times"
            error = {"code": "worker_lost", "message": lost}
            if end_job(store, job_id, ["running"], "failed", error):
                handled.append(job_id)
    return handled


def end_job(
    store: JobStore,
    job_id: str,
    allowed: list[str],
    status: str,
    error: dict | None = None,
    *,
    owner_worker: str | None = None,
    **fields,
) -> bool:
    """The one way a job ends: its terminal status (only from ``allowed`` and, with ``owner_worker``,
    only while the job is that worker's), then its terminal event and, when asked for, its terminal
    webhook. False when the job had moved on (another path ended it first)."""
    if not store.transition(
        job_id, allowed, status, owner_worker=owner_worker, error=error, finished_at=now(), **fields
    ):
        return False
    store.add_event(job_id, "terminal", {"status": status, **({"error": error} if error else {})})
    rec = store.get(job_id)
    if rec and rec.get("webhook_url") and "terminal" in (rec.get("webhook_events") or []):
        queue_delivery(store.r, store.p, rec, "terminal")
    return True


def enqueue_or_fail(store: JobStore, queue_name: str, job_id: str) -> bool:
    """Enqueue a queued record on ``queue_name``; if Redis refuses, fail it rather than leave it queued
    forever. The record names its RQ entry before the entry exists, so a worker that takes the entry at
    once finds it the record's current one (a claim runs only the current entry)."""
    try:
        rid = rq_job_id(job_id)
        store.update(job_id, rq_id=rid, queue=queue_name, enqueued_at=now())
        enqueue(store.r, queue_name, job_id, rid)
        return True
    except Exception as exc:
        error = {"code": "enqueue_failed", "message": f"the job could not be queued: {exc}"[:300]}
        end_job(store, job_id, ["queued"], "failed", error)
        return False


def sweep_orphans(store: JobStore, storage, min_age_s: float | None = None) -> int:
    """Delete the stored objects of jobs that no record owns any more (deleted, or expired with their
    record's TTL) and that no upload is writing, once their newest object is ``min_age_s`` old
    (``MESHTEX_SWEEP_MIN_AGE_S``): a Redis that lost its data owns nothing, and the margin keeps the
    objects while it is restored. Returns how many jobs' objects went."""
    if min_age_s is None:
        min_age_s = _setting("sweep_min_age_s")
    removed = 0
    for prefix in storage.children("jobs"):
        job_id = prefix.rsplit("/", 1)[-1]
        if store.owns_objects(job_id):
            continue
        newest = storage.newest_mtime(prefix)
        if newest is not None and now() - newest < min_age_s:
            continue
        if store.owns_objects(job_id):  # an upload that began while the listing ran
            continue
        storage.delete_prefix(prefix)
        removed += 1
    return removed
