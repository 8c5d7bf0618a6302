"""The public view of a job (``JobPublic``) built from its record: what the API returns, what webhooks
carry. Job domain: no web framework here, so the worker can import it."""

from __future__ import annotations

from datetime import UTC, datetime

from service.domain.schemas import JobPublic


def _iso(ts: float | None) -> datetime | None:
    return None if ts is None else datetime.fromtimestamp(ts, UTC)


def public_dict(rec: dict, position: int | None) -> dict:
    """The JSON form of :class:`JobPublic` built straight from a record (the polling hot path skips
    model validation; :func:`job_public` validates this same dict)."""
    base = f"/v1/jobs/{rec['id']}"
    progress = {
        "stage": None,
        "step": 0,
        "total": 0,
        "fraction": 0.0,
        "eta_s": None,
        **(rec.get("progress") or {}),
    }
    return {
        "id": rec["id"],
        "kind": rec.get("kind", "texture"),
        "status": rec["status"],
        "queue_position": position,
        "progress": progress,
        "created_at": _iso_text(rec["created_at"]),
        "started_at": _iso_text(rec.get("started_at")),
        "finished_at": _iso_text(rec.get("finished_at")),
        "params": rec.get("params") or {},
        "input_name": rec.get("input_name"),
        "warnings": rec.get("warnings") or [],
        "error": rec.get("error") or None,
        "artifacts": {name: f"{base}/artifacts/{name}" for name in rec.get("artifacts") or []},
        "metrics": rec.get("metrics"),
        "attempts": rec.get("attempts", 0),
        "step": rec.get("step") or None,
        "prep_attempts": rec.get("prep_attempts"),
        "webhook_url": rec.get("webhook_url") or None,
        "cancel_requested": bool(rec.get("cancel_requested")),
        "links": {"self": base, "events": f"{base}/events", "cancel": f"{base}/cancel"},
    }


def _iso_text(ts: float | None) -> str | None:
    """Timestamps as pydantic writes UTC datetimes."""
    return None if ts is None else _iso(ts).isoformat().replace("+00:00", "Z")


def job_public(rec: dict, position: int | None = None) -> JobPublic:
    """The validated :class:`JobPublic` of a record; ``position``: its place in the queue, if known."""
    return JobPublic.model_validate(public_dict(rec, position))
