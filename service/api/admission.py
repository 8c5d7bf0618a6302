"""What a request must pass before its body is read: the key's rate, its quotas of records and stored
bytes, and one of the uploads in flight for its key and its address (429s with their codes)."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

from fastapi import Request
from starlette.concurrency import run_in_threadpool

from service.api.problems import ProblemError
from service.domain.settings import Settings
from service.domain.store import JobStore
from service.domain.submit import QuotaExceeded, check_quota


async def check_rate(store: JobStore, settings: Settings, owner: str) -> None:
    """429 ``rate_limited`` (with Retry-After) past ``owner``'s requests a minute; counts this one."""
    retry = await run_in_threadpool(store.hit_rate, owner, settings.rate_limit_per_minute)
    if retry is not None:
        raise ProblemError(
            429,
            "rate_limited",
            f"more than {settings.rate_limit_per_minute} requests a minute",
            headers={"Retry-After": str(retry)},
        )


def quota_exceeded(detail: str) -> ProblemError:
    return ProblemError(429, "quota_exceeded", detail)


def check_quota_now(store: JobStore, settings: Settings, owner: str) -> None:
    """429 ``quota_exceeded`` before a byte is read when the key keeps all it may already."""
    try:
        check_quota(store, owner, settings.max_records_per_key, settings.max_stored_bytes_per_key)
    except QuotaExceeded as exc:
        raise quota_exceeded(str(exc)) from None


@contextmanager
def upload_slot(request: Request, settings: Settings, owner: str) -> Iterator[None]:
    """One of the uploads this process reads at once for ``owner`` and for the client's address
    (``MESHTEX_MAX_UPLOADS_PER_KEY``, ``_PER_ADDRESS``), held while the body is read and checked;
    429 ``too_many_uploads`` when either is taken."""
    address = request.client.host if request.client else "-"
    by_key = request.app.state.uploads_by_key.acquire(owner)
    by_address = request.app.state.uploads_by_address.acquire(address) if by_key else None
    if by_key is None or by_address is None:
        if by_key is not None:
            by_key()
        which = "this key" if by_key is None else "this address"
        limit = settings.max_uploads_per_key if by_key is None else settings.max_uploads_per_address
        raise ProblemError(
            429,
            "too_many_uploads",
            f"{which} has {limit} uploads in flight already, as many as this server reads at once",
            headers={"Retry-After": "5"},
        )
    try:
        yield
    finally:
        by_address()
        by_key()


def too_many_active(settings: Settings) -> ProblemError:
    return ProblemError(
        429,
        "too_many_active_jobs",
        f"at most {settings.max_active_jobs_per_key} queued or running jobs per key",
        headers={"Retry-After": str(settings.active_jobs_retry_after_s)},
    )
