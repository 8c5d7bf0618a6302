"""Accepting a job: a validated :class:`Submission` in, a queued record out (or the job an earlier
request with the same Idempotency-Key created). The HTTP face parses and checks the upload; this
module decides, and raises its own small exceptions that the route turns into problems."""

from __future__ import annotations

import contextlib
import hashlib
import json
from dataclasses import dataclass, field
from typing import Literal

from engine.costs import texture_size_advice
from engine.params import TextureParams, texture_params
from service.domain.queue import enqueue_or_fail
from service.domain.schemas import ImagesJobParams, TextureJobParams
from service.domain.store import JobStore, now


class SubmitError(Exception):
    """A job that is not accepted; ``code`` is the stable problem code."""

    code = "submit_refused"

    def __init__(self, message: str) -> None:
        super().__init__(message)
        self.message = message


class TooManyActiveJobs(SubmitError):
    code = "too_many_active_jobs"


class IdempotencyKeyReused(SubmitError):
    code = "idempotency_key_reused"


class IdempotentJobGone(SubmitError):
    code = "idempotency_job_gone"


class QueueUnavailable(SubmitError):
    code = "queue_unavailable"


@dataclass(frozen=True)
class StoredInput:
    """The job's input as the upload left it in storage."""

    filename: str | None
    key: str
    sha256: str
    size: int = 0


@dataclass(frozen=True)
class Submission:
    """One job as the caller asked for it, already validated."""

    kind: Literal["texture", "images"]
    params: TextureJobParams | ImagesJobParams
    input: StoredInput | None = None
    webhook_url: str | None = None
    webhook_events: tuple[str, ...] = ("terminal",)
    # a texture job's concept art: {the image's name in params.references: where it is stored}
    references: dict[str, StoredInput] = field(default_factory=dict)

    def fingerprint(self) -> str:
        """What makes two requests the same one, for Idempotency-Key."""
        body = {
            "kind": self.kind,
            "params": self.params.model_dump(),
            "file": self.input.sha256 if self.input else None,
            "references": {name: ref.sha256 for name, ref in sorted(self.references.items())},
            "webhook": self.webhook_url,
        }
        return hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()


@dataclass(frozen=True)
class Accepted:
    """The job's record; ``replayed`` when it is the one an earlier request with the key created (the
    caller's new upload is then not used)."""

    record: dict
    replayed: bool = False


class QuotaExceeded(Exception):
    """The key keeps as many job records, or as many bytes in the store, as it may."""


def check_quota(store: JobStore, owner: str, max_records: int, max_bytes: int, adding: int = 0) -> None:
    """Raise :class:`QuotaExceeded` when ``owner`` keeps ``max_records`` jobs already, or when its
    kept jobs' bytes plus ``adding`` would pass ``max_bytes``."""
    records, stored = store.usage(owner)
    if records >= max_records:
        raise QuotaExceeded(
            f"this key keeps {records} job records, its quota (MESHTEX_MAX_RECORDS_PER_KEY); delete "
            "jobs it no longer needs, or wait for them to expire"
        )
    if stored + adding > max_bytes:
        raise QuotaExceeded(
            f"this key's jobs keep {stored} bytes in the store and this upload adds {adding}: past its "
            f"quota of {max_bytes} bytes (MESHTEX_MAX_STORED_BYTES_PER_KEY); delete jobs it no longer needs"
        )


def submit(
    store: JobStore,
    *,
    queue_name: str,
    owner: str,
    job_id: str,
    submission: Submission,
    max_active: int,
    idempotency_key: str | None = None,
    prep_queue_name: str | None = None,
    quota: tuple[int, int] | None = None,
) -> Accepted:
    """Create the record of ``job_id`` and enqueue it (a texture job on ``prep_queue_name`` when there is
    one: its preparation step runs first, then hands it to ``queue_name``). ``quota``: the most records
    and stored bytes the key may keep (:func:`check_quota`). Raises :class:`TooManyActiveJobs`,
    :class:`QuotaExceeded`,
    :class:`IdempotencyKeyReused`, :class:`IdempotentJobGone` or :class:`QueueUnavailable`."""
    fingerprint = submission.fingerprint()
    if idempotency_key:
        seen = store.idempotency(owner, idempotency_key)
        if seen is not None:
            return _replay(store, seen, fingerprint)
    if store.active_count(owner) >= max_active:
        raise TooManyActiveJobs(f"at most {max_active} queued or running jobs per key")
    if quota is not None:
        adding = (submission.input.size if submission.input else 0) + sum(
            r.size for r in submission.references.values()
        )
        check_quota(store, owner, *quota, adding=adding)
    if idempotency_key and not store.remember_idempotency(owner, idempotency_key, fingerprint, job_id):
        return _replay(store, store.idempotency(owner, idempotency_key), fingerprint)  # lost a race

    try:
        return Accepted(_create(store, queue_name, owner, job_id, submission, fingerprint, prep_queue_name))
    except BaseException:
        # not accepted after all (the queue refused, or Redis failed half-way): the key must not name
        # this job, so that a retry with it makes a new one instead of replaying a failure
        if idempotency_key:
            with contextlib.suppress(Exception):
                store.forget_idempotency(owner, idempotency_key, job_id)
        raise


def _create(
    store: JobStore,
    queue_name: str,
    owner: str,
    job_id: str,
    submission: Submission,
    fingerprint: str,
    prep_queue_name: str | None = None,
) -> dict:
    source = submission.input
    prep = prep_queue_name if submission.kind == "texture" else None
    rec = {
        "id": job_id,
        "kind": submission.kind,
        "owner": owner,
        "status": "queued",
        "created_at": now(),
        "params": submission.params.model_dump(),
        "input_name": source.filename if source else None,
        "warnings": job_warnings(store, submission),
        "input_key": source.key if source else None,
        "input_bytes": (source.size if source else 0) + sum(r.size for r in submission.references.values()),
        "reference_keys": {name: ref.key for name, ref in submission.references.items()} or None,
        "progress": {"stage": "queued"},
        "attempts": 0,
        "webhook_url": submission.webhook_url,
        "webhook_events": list(submission.webhook_events),
        "fingerprint": fingerprint,
        "step": "prep" if prep else None,
        "queue": prep or queue_name,
    }
    store.create(rec)
    store.add_usage(owner, job_id, rec["created_at"], rec["input_bytes"])
    store.add_event(job_id, "status", {"status": "queued", **({"step": "prep"} if prep else {})})
    if not enqueue_or_fail(store, prep or queue_name, job_id):
        raise QueueUnavailable("the job could not be queued; it is marked failed")
    return store.get(job_id) or rec


def engine_params(params: TextureJobParams, quality: str = "standard") -> tuple[str, TextureParams]:
    """(the model named, the engine's parameters) of a texture job's params: their quality's preset
    filled (unset: ``quality``). The API's model refused at submit what the engine would refuse, so
    this never fails (:func:`engine.params.texture_params`)."""
    return params.model, texture_params(params, params.model, quality)


def job_warnings(store: JobStore, submission: Submission) -> list[dict]:
    """What the owner of a texture job should know before it runs: a texture far finer than its views
    resolve (:func:`engine.costs.texture_size_advice`, at the model's measured rates)."""
    if submission.kind != "texture":
        return []
    model, params = engine_params(submission.params)
    advice = texture_size_advice(params, store.stage_rates(model) if model != "auto" else None)
    return [advice] if advice else []


def memory_room(store: JobStore, budget_setting: str, model: str) -> int | None:
    """The most bytes a job of ``model`` may take on a live model worker that runs it: its budget less
    what it holds between jobs, as its heartbeat says. With no such worker, this server's own
    ``MESHTEX_MEMORY_BUDGET`` when it names a size; None (not known: the worker checks) for auto."""
    from engine.params import parse_memory

    rooms = [
        int(w["memory"]["budget_bytes"]) - int(w["memory"]["resident_bytes"])
        for w in store.live_workers()
        if w.get("role") != "prep"
        and isinstance(w.get("memory"), dict)
        and (model == "auto" or (w.get("models") or {}).get(model))
    ]
    if rooms:
        return max(rooms)
    value = parse_memory(budget_setting, "MESHTEX_MEMORY_BUDGET")
    return None if value is None else int(value)


def _replay(store: JobStore, seen: dict, fingerprint: str) -> Accepted:
    if seen["fingerprint"] != fingerprint:
        raise IdempotencyKeyReused("this Idempotency-Key was used with a different payload")
    rec = store.get(seen["job_id"])
    if rec is None:
        raise IdempotentJobGone("the job this Idempotency-Key created is gone")
    return Accepted(rec, replayed=True)
