"""Jobs: submit, list, read, cancel and delete."""

from __future__ import annotations

import json
import logging
import re
from contextlib import suppress
from pathlib import Path
from typing import Annotated

from fastapi import APIRouter, Header, Query, Request
from fastapi.responses import JSONResponse, Response
from starlette.concurrency import run_in_threadpool

from service.api import metrics as prom
from service.api.admission import check_quota_now, check_rate, too_many_active, upload_slot
from service.api.deps import (
    CURSOR_PATTERN,
    JobIdPath,
    PrincipalDep,
    SettingsDep,
    StorageDep,
    StoreDep,
    check_job_id,
    job_or_404,
    to_public,
    visible,
)
from service.api.problems import ProblemError, problem_responses
from service.api.submission import create_job_body, read_form, read_submission, submit_job
from service.api.uploads import remove_spool
from service.domain.jobview import public_dict
from service.domain.queue import (
    end_job,
    queue_of,
    remove_from_queue,
)
from service.domain.schemas import (
    JobList,
    JobPublic,
    Status,
)
from service.domain.storage import StorageError
from service.domain.store import JobStore, new_job_id, now

log = logging.getLogger("meshtex")


router = APIRouter(prefix="/v1")


def _job_links() -> dict:
    """OpenAPI links from a created job to the operations on it (clients and schemathesis follow them)."""
    ops = {
        "GetJob": "get_job_v1_jobs__job_id__get",
        "CancelJob": "cancel_job_v1_jobs__job_id__cancel_post",
        "DeleteJob": "delete_job_v1_jobs__job_id__delete",
        "JobEvents": "job_events_v1_jobs__job_id__events_get",
    }
    by_id = {"job_id": "$response.body#/id"}
    return {name: {"operationId": op, "parameters": by_id} for name, op in ops.items()}


@router.post(
    "/jobs",
    status_code=202,
    response_model=JobPublic,
    summary="Submit a job (multipart: file + params JSON)",
    responses={
        202: {"links": _job_links(), "headers": {"Location": {"schema": {"type": "string"}}}},
        **problem_responses(
            (408, "upload_stalled: no byte of the body came for MESHTEX_BODY_IDLE_S seconds"),
            (413, "the upload is over a limit: bytes, faces, placed parts or image pixels"),
            (415, "the file is not a mesh this service reads, or the mask not a PNG or JPEG"),
            (
                422,
                "the params, file or webhook cannot be used; among the codes that depend on the file or "
                "the server rather than on this schema: unknown_material and empty_selection (materials "
                "names what the file lacks; the problem's materials member lists what it has), "
                "too_many_variants (more looks than the server's MESHTEX_MAX_VARIANTS), "
                "duplicate_variant_names (two looks' names equal regardless of case), "
                "over_memory_budget (the job's memory, estimated from its params and the mesh's "
                "materials, fits no worker's MESHTEX_MEMORY_BUDGET; the detail gives the estimate), "
                "reference_missing, reference_unnamed and reference_duplicate (the reference parts "
                "and params.references do not match by file name), reference_unreadable and "
                "reference_empty (an image that cannot be read, or shows no subject), "
                "idempotency_key_reused",
            ),
            (
                429,
                "rate limit, active-job cap, uploads in flight or in validation (see Retry-After), or "
                "quota_exceeded (the key keeps all the job records or stored bytes it may)",
            ),
        ),
    },
    openapi_extra={"requestBody": create_job_body()},
)
async def create_job(
    request: Request,
    settings: SettingsDep,
    store: StoreDep,
    storage: StorageDep,
    who: PrincipalDep,
    idempotency_key: Annotated[str | None, Header(max_length=200)] = None,
) -> JSONResponse:
    await check_rate(store, settings, who.owner)
    if await run_in_threadpool(store.active_count, who.owner) >= settings.max_active_jobs_per_key:
        raise too_many_active(settings)  # before a byte is read
    await run_in_threadpool(check_quota_now, store, settings, who.owner)
    with upload_slot(request, settings, who.owner):
        return await _accept_upload(request, settings, store, storage, who.owner, idempotency_key)


async def _accept_upload(
    request: Request, settings, store, storage, owner: str, idempotency_key: str | None
) -> JSONResponse:
    """Read, check and submit one upload; its objects go unless a job was accepted with them."""
    job_id = new_job_id()
    await run_in_threadpool(store.mark_upload, job_id)  # the sweeper leaves an upload in flight alone
    spools: list[Path] = []
    try:
        try:
            form = await read_form(request, storage, settings, f"jobs/{job_id}/input", spools)
        except ProblemError:
            await run_in_threadpool(storage.delete_prefix, f"jobs/{job_id}")
            raise
        try:
            submission = await read_submission(request, settings, form, job_id, owner)
            accepted = await run_in_threadpool(
                submit_job, store, settings, owner, job_id, submission, idempotency_key
            )
        except BaseException:  # not accepted: its upload goes (an accepted job keeps it, come what may)
            with suppress(StorageError):
                await run_in_threadpool(storage.delete_prefix, f"jobs/{job_id}")
            raise
        headers = {"Location": f"/v1/jobs/{accepted.record['id']}"}
        if accepted.replayed:  # the first request's job owns its own upload
            await run_in_threadpool(storage.delete_prefix, f"jobs/{job_id}")
            headers["Idempotent-Replayed"] = "true"
        else:
            prom.JOBS_SUBMITTED.labels(submission.kind).inc()
            log.info(
                "job %s accepted: key %s, %s, input %s",
                job_id, owner, submission.kind, submission.input.filename if submission.input else None,
            )  # fmt: skip
        body = await run_in_threadpool(to_public, accepted.record, request)
        return JSONResponse(body.model_dump(mode="json"), status_code=202, headers=headers)
    finally:
        for spool in spools:  # the local copies for validation go on every path
            remove_spool(spool)
        await run_in_threadpool(store.unmark_upload, job_id)


@router.get("/jobs", response_model=JobList, summary="The caller's jobs, newest first")
def list_jobs(
    request: Request,
    store: StoreDep,
    who: PrincipalDep,
    status: Annotated[Status | None, Query(description="only the jobs with this status")] = None,
    cursor: Annotated[
        str | None,
        Query(
            max_length=200,
            description="next_cursor of the page before",
            json_schema_extra={"pattern": CURSOR_PATTERN},
        ),
    ] = None,
    limit: Annotated[int, Query(ge=1, le=100)] = 20,
) -> JobList:
    if cursor is not None and not _valid_cursor(cursor):
        raise ProblemError(422, "invalid_cursor", "the cursor is not one this server issued")
    items, nxt = store.list(
        None if who.admin else who.owner,
        status=status,
        cursor=cursor,
        limit=limit,
    )
    return JobList(items=[to_public(r, request) for r in items], next_cursor=nxt)


@router.get("/jobs/{job_id}", response_model=JobPublic, summary="One job")
async def get_job(job_id: JobIdPath, request: Request, who: PrincipalDep) -> Response:
    # the hot polling path: asyncio Redis in one round trip, no thread hop, the fewest dependencies
    # (each costs a solve per request), the JSON written straight from the record
    check_job_id(job_id)
    store: JobStore = request.app.state.store
    aredis = request.app.state.aredis
    if aredis is None:
        return to_public(job_or_404(store, job_id, who), request)
    rec, position = await store.aget_with_position(
        aredis, job_id, request.app.state.queue_key, request.app.state.prep_queue
    )
    rec = visible(rec, job_id, who)
    return Response(json.dumps(public_dict(rec, position)), media_type="application/json")


@router.post(
    "/jobs/{job_id}/cancel",
    response_model=JobPublic,
    summary="Cancel a job",
    responses={
        200: {"description": "the job has ended: canceled before it ran, or already finished (a no-op)"},
        202: {
            "model": JobPublic,
            "description": "the job is running: the cancel is requested (cancel_requested true) and "
            "the job ends canceled at its next step",
        },
    },
)
def cancel_job(
    job_id: JobIdPath, request: Request, settings: SettingsDep, store: StoreDep, who: PrincipalDep
) -> JSONResponse:
    rec = job_or_404(store, job_id, who)
    if rec["status"] == "queued":
        if end_job(
            store, job_id, ["queued"], "canceled", {"code": "canceled", "message": "canceled before it ran"}
        ):
            if rec.get("rq_id"):
                remove_from_queue(request.app.state.redis, queue_of(rec, settings.queue_name), rec["rq_id"])
            with suppress(Exception):  # a job canceled before it ran keeps no upload nor prepared files
                request.app.state.storage.delete_prefix(f"jobs/{job_id}/prep")
                request.app.state.storage.delete_prefix(f"jobs/{job_id}/input")
                store.drop_usage(rec["owner"], job_id, int(rec.get("input_bytes") or 0))
        else:
            store.update(job_id, cancel_requested="1")
    elif rec["status"] == "running":
        store.update(job_id, cancel_requested="1")
        store.add_event(job_id, "log", {"message": "cancel requested"})
    body = to_public(store.get(job_id) or rec, request)
    ended = body.status not in ("queued", "running")
    return JSONResponse(body.model_dump(mode="json"), status_code=200 if ended else 202)


@router.delete("/jobs/{job_id}", status_code=204, summary="Delete a job's record and artifacts")
def delete_job(job_id: JobIdPath, store: StoreDep, storage: StorageDep, who: PrincipalDep) -> Response:
    rec = job_or_404(store, job_id, who)
    if rec["status"] in ("queued", "running"):
        store.update(job_id, cancel_requested="1")
        store.transition(job_id, ["queued"], "canceled", finished_at=now())
    store.delete(job_id, rec["owner"])
    storage.delete_prefix(f"jobs/{job_id}")
    store.drop_usage(rec["owner"], job_id)
    return Response(status_code=204)


def _valid_cursor(cursor: str) -> bool:
    """``<finite score>:<job uuid>`` as :meth:`JobStore.list` issues it."""
    return re.fullmatch(CURSOR_PATTERN, cursor) is not None
