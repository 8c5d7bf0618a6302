"""Queueing through RQ: a dotted path and the job id, JSON-serialized; nothing else travels."""

from __future__ import annotations

from service.store import JobStore, now

JOB_FUNCTION = "worker.tasks.run_job"
FAILURE_CALLBACK = "worker.tasks.on_rq_failure"


def rq_queue(redis, name: str):
    from rq import Queue
    from rq.serializers import JSONSerializer

    return Queue(name, connection=redis, serializer=JSONSerializer)


def rq_job_id(job_id: str, attempt: int) -> str:
    return f"{job_id}_{attempt}"


def enqueue(redis, queue_name: str, job_id: str, attempt: int) -> str:
    """Put the job on the RQ queue; RQ's own result expires quickly, the record is ours."""
    rid = rq_job_id(job_id, attempt)
    from rq import Callback

    rq_queue(redis, queue_name).enqueue_call(
        JOB_FUNCTION,
        args=(job_id,),
        job_id=rid,
        timeout=-1,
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


def reap_lost_jobs(store: JobStore, queue_name: str, max_attempts: int) -> list[str]:
    """Running jobs whose worker stopped sending heartbeats: requeue them a bounded number of times,
    then fail them with ``worker_lost``. Safe to run from several processes at once."""
    handled = []
    for job_id in store.running_ids():
        rec = store.get(job_id)
        if rec is None:
            store.r.srem(store.k_running, job_id)
            continue
        worker = rec.get("worker")
        if rec["status"] != "running" or (worker and store.r.exists(store.k_worker(worker))):
            continue
        if not store.r.set(f"{store.p}:reap:{job_id}:{rec['attempts']}", "1", nx=True, ex=300):
            continue
        if rec["attempts"] < max_attempts:
            if store.transition(job_id, ["running"], "queued", worker="", progress={"stage": "queued"}):
                store.add_event(job_id, "log", {"message": f"worker {worker} was lost; requeued"})
                store.add_event(job_id, "status", {"status": "queued"})
                rid = enqueue(store.r, queue_name, job_id, rec["attempts"] + 1)
                store.update(job_id, rq_id=rid)
                handled.append(job_id)
        else:
            error = {
                "code": "worker_lost",
                "message": f"the worker running this job was lost {rec['attempts']} times",
            }
            if store.transition(job_id, ["running"], "failed", error=error, finished_at=now()):
                store.add_event(job_id, "terminal", {"status": "failed", "error": error})
                handled.append(job_id)
    return handled
