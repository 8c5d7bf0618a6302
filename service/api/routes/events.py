"""Server-Sent Events of a job, read from its Redis stream through FastAPI's own SSE support.

The checks that can refuse a stream (404, 422, 503) run in :func:`open_stream`, a dependency, so they
answer with problem+json before any header of the stream is sent.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import re
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass
from typing import Annotated

from fastapi import APIRouter, Depends, Request
from fastapi.sse import EventSourceResponse, ServerSentEvent

from service.api import metrics as prom
from service.api.deps import (
    STREAM_ID_PATTERN,
    JobIdPath,
    PrincipalDep,
    SettingsDep,
    StoreDep,
    check_job_id,
    to_public,
    visible,
)
from service.api.problems import ProblemError
from service.domain.schemas import EVENTS
from service.domain.settings import Settings
from service.domain.store import BELL, TERMINAL, JobStore

router = APIRouter(prefix="/v1")

_EVENT_SCHEMA = {
    "description": "one event: a JobPublic-shaped job in data for terminal, its change for the others",
    "type": "object",
    "required": ["data"],
    "properties": {
        "id": {"type": "string", "pattern": STREAM_ID_PATTERN},
        "event": {"type": "string", "enum": list(EVENTS)},
        "data": {"type": "string", "contentMediaType": "application/json"},
        "retry": {"type": "integer", "minimum": 0},
    },
}


@dataclass(frozen=True)
class StreamStart:
    """A stream that passed its checks: the job and the event id to resume after."""

    job_id: str
    after: str


def _valid_stream_id(text: str) -> bool:
    return re.fullmatch(STREAM_ID_PATTERN, text) is not None


async def open_stream(
    job_id: JobIdPath, request: Request, settings: SettingsDep, store: StoreDep, who: PrincipalDep
) -> AsyncIterator[StreamStart]:
    """The job is the caller's, the resume id is one this server sent, and a slot is free; the slot is
    held until the stream ends (the exit of this dependency runs after the response)."""
    check_job_id(job_id)
    visible(await _get(request, store, job_id), job_id, who)
    given = (request.headers.get("last-event-id"), request.query_params.get("last_event_id"))
    if any(value is not None and not _valid_stream_id(value) for value in given):
        raise ProblemError(422, "invalid_last_event_id", "Last-Event-ID must be an id this server sent")
    release = request.app.state.streams.acquire(who.owner)  # check and count with no await between
    if release is None:
        raise ProblemError(
            503,
            "too_many_streams",
            f"too many event streams are open (at most {settings.max_event_streams}, "
            f"{settings.max_event_streams_per_key} per key); poll GET /v1/jobs/{{id}} or retry",
            headers={"Retry-After": "5"},
        )
    try:
        yield StreamStart(job_id, given[0] or given[1] or "0-0")
    finally:
        release()


@router.get(
    "/jobs/{job_id}/events",
    summary="Server-Sent Events of a job (resumable with Last-Event-ID)",
    response_class=EventSourceResponse,
    responses={200: {"content": {"text/event-stream": {"schema": _EVENT_SCHEMA}}}},
    openapi_extra={
        "parameters": [
            {
                "name": "Last-Event-ID",
                "in": "header",
                "required": False,
                "description": "resume after this event id (EventSource sends it on reconnect)",
                "schema": {"type": "string", "pattern": STREAM_ID_PATTERN},
            },
            {
                "name": "last_event_id",
                "in": "query",
                "required": False,
                "description": "the same, for clients that cannot set headers",
                "schema": {"type": "string", "pattern": STREAM_ID_PATTERN},
            },
        ]
    },
)
async def job_events(
    start: Annotated[StreamStart, Depends(open_stream)],
    request: Request,
    settings: SettingsDep,
    store: StoreDep,
) -> AsyncIterator[ServerSentEvent]:
    areader = request.app.state.stream_redis
    job_id, after = start.job_id, start.after
    last_ping = opened = time.monotonic()
    prom.SSE_OPEN.inc()
    try:
        yield ServerSentEvent(retry=2000)
        while True:
            if await request.is_disconnected() or time.monotonic() - opened >= settings.sse_max_s:
                return
            entries = await _read_events(areader, store, job_id, after, settings)
            for eid, kind, data in entries:
                after = eid
                if kind == "terminal":
                    rec = await _get(request, store, job_id)
                    data = to_public(rec, request).model_dump(mode="json") if rec else data
                yield ServerSentEvent(id=eid, event=kind, raw_data=json.dumps(data))
                if kind == "terminal":
                    return
            if not entries:
                rec = await _get(request, store, job_id)
                if rec is None:
                    return
                if rec["status"] in TERMINAL and not await _read_events(
                    areader, store, job_id, after, settings, block=False
                ):
                    return
                if time.monotonic() - last_ping >= settings.sse_ping_s:
                    last_ping = time.monotonic()
                    yield ServerSentEvent(comment="ping")
    finally:
        prom.SSE_OPEN.dec()


async def _get(request: Request, store: JobStore, job_id: str) -> dict | None:
    aredis = request.app.state.aredis
    return await store.aget(aredis, job_id) if aredis is not None else store.get(job_id)


async def _read_events(
    areader, store: JobStore, job_id: str, after: str, settings: Settings, block: bool = True
) -> list[tuple[str, str, dict]]:
    key = store.k_events(job_id)
    if areader is not None and block:
        res = await areader.xread({key: after}, count=100, block=int(min(settings.sse_ping_s, 5.0) * 1000))
    elif areader is not None:
        res = await areader.xread({key: after}, count=100)
    else:  # embedded (fakeredis cannot block a reader): wait for the store's bell, then read again
        async with BELL.listening(job_id) as rung:
            res = store.r.xread({key: after}, count=100)
            if not res and block:
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(rung.wait(), min(settings.sse_ping_s, 5.0))
                res = store.r.xread({key: after}, count=100)
    out = []
    for _stream, items in res or []:
        for eid, fields in items:
            f = {
                (k.decode() if isinstance(k, bytes) else k): (v.decode() if isinstance(v, bytes) else v)
                for k, v in fields.items()
            }
            out.append((eid.decode() if isinstance(eid, bytes) else eid, f["type"], json.loads(f["data"])))
    return out
