"""The HTTP face: FastAPI routes for jobs, events, artifacts, health, metrics and models.

Routes raise :class:`ProblemError`; domain code raises its own exceptions. No torch here: the service
enqueues ``worker.tasks.run_job`` by dotted path with the job id.
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import logging
import re
import time
from contextlib import asynccontextmanager, suppress
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

from fastapi import APIRouter, Depends, FastAPI, Header, Query, Request
from fastapi import Path as PathParam
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, Response, StreamingResponse
from fastapi.security import APIKeyHeader, HTTPAuthorizationCredentials, HTTPBearer
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.staticfiles import StaticFiles

from service import metrics as prom
from service.errors import (
    PROBLEM,
    ProblemError,
    http_handler,
    problem_handler,
    problem_response,
    redis_handler,
    storage_handler,
    unhandled_handler,
    validation_handler,
)
from service.jobview import job_public, public_dict
from service.queue import (
    enqueue_or_fail,
    finish,
    queue_position,
    reap_lost_jobs,
    remove_from_queue,
    rq_queue,
    sweep_orphans,
)
from service.schemas import (
    ARTIFACTS,
    EVENTS,
    Health,
    ImagesJobParams,
    JobList,
    JobPublic,
    ModelInfo,
    ModelList,
    Problem,
    Status,
    TextureJobParams,
)
from service.settings import Settings, hash_key
from service.storage import Storage, StorageError, StorageUnavailable, open_storage
from service.store import TERMINAL, JobStore, new_job_id, now
from service.uploads import BadUpload, UploadTooLarge, parse_upload
from service.webhooks import WebhookURLError, check_webhook_url

log = logging.getLogger("meshtex")
STATIC_DIR = Path(__file__).resolve().parent / "static"
MAX_WEBHOOK_URL = 2048


@dataclass(frozen=True)
class Principal:
    owner: str
    admin: bool


# --------------------------------------------------------------------------------------------------
# dependencies


async def get_settings(request: Request) -> Settings:
    return request.app.state.settings


async def get_store(request: Request) -> JobStore:
    return request.app.state.store


async def get_storage(request: Request) -> Storage:
    return request.app.state.storage


bearer_scheme = HTTPBearer(auto_error=False, scheme_name="bearer", description="an API key as a bearer token")
api_key_scheme = APIKeyHeader(name="X-API-Key", auto_error=False, scheme_name="apiKey")


def principal_for(request: Request, key: str | None) -> Principal:
    """Who holds ``key`` (any caller when the server has no keys); 401 problem when nobody does."""
    settings: Settings = request.app.state.settings
    if not settings.auth_enabled:
        return Principal("anonymous", True)
    if not key:
        raise ProblemError(
            401,
            "unauthorized",
            "an API key is required (Authorization: Bearer KEY or X-API-Key)",
            headers={"WWW-Authenticate": "Bearer"},
        )
    entry = request.app.state.keys.get(hash_key(key))
    if entry is None:
        raise ProblemError(
            401, "unauthorized", "the API key is not valid", headers={"WWW-Authenticate": "Bearer"}
        )
    return Principal(*entry)


async def get_principal(
    request: Request,
    bearer: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer_scheme)],
    api_key: Annotated[str | None, Depends(api_key_scheme)],
) -> Principal:
    return principal_for(request, api_key or (bearer.credentials.strip() if bearer else None))


SettingsDep = Annotated[Settings, Depends(get_settings)]
StoreDep = Annotated[JobStore, Depends(get_store)]
StorageDep = Annotated[Storage, Depends(get_storage)]
PrincipalDep = Annotated[Principal, Depends(get_principal)]


def _position(request: Request | None, rec: dict) -> int | None:
    if request is None or rec["status"] != "queued" or not rec.get("rq_id"):
        return None
    return queue_position(request.app.state.redis, request.app.state.settings.queue_name, rec["rq_id"])


def to_public(rec: dict, request: Request | None = None, *, position: int | None = None) -> JobPublic:
    if position is None:
        position = _position(request, rec)
    return job_public(rec, position)


UUID_PATTERN = "[0-9a-fA-F]{8}-[0-9a-fA-F]{4}-[0-9a-fA-F]{4}-[0-9a-fA-F]{4}-[0-9a-fA-F]{12}"
UUID_RE = re.compile(UUID_PATTERN)
# ``<score>:<job id>`` as JobStore.list issues it (the exponent's two digits keep every score finite)
CURSOR_PATTERN = r"^[0-9]{1,20}(\.[0-9]{1,20})?(e[+-]?[0-9]{1,2})?:" + UUID_PATTERN + "$"
# a Redis stream id: milliseconds and a sequence, each below 2**64
STREAM_ID_PATTERN = r"^[0-9]{1,19}(-[0-9]{1,19})?$"
JobIdPath = Annotated[
    str, PathParam(description="the job's id (a UUID)", json_schema_extra={"format": "uuid"})
]
ArtifactName = Annotated[
    str, PathParam(description="an artifact's name", json_schema_extra={"enum": sorted(ARTIFACTS)})
]


def _check_id(job_id: str) -> None:
    if not UUID_RE.fullmatch(job_id):  # the canonical 8-4-4-4-12 form, as the spec says
        raise ProblemError(422, "invalid_job_id", f"job id must be a UUID, got {job_id[:64]!r}")


def _visible(rec: dict | None, job_id: str, who: Principal) -> dict:
    if rec is None or (not who.admin and rec.get("owner") != who.owner):
        raise ProblemError(404, "job_not_found", f"no job {job_id}")
    return rec


def _job_or_404(store: JobStore, job_id: str, who: Principal) -> dict:
    _check_id(job_id)
    return _visible(store.get(job_id), job_id, who)


# --------------------------------------------------------------------------------------------------
# routes

router = APIRouter(prefix="/v1")


MESH_MEDIA_TYPES = (
    "model/gltf-binary",
    "model/gltf+json",
    "model/obj",
    "model/stl",
    "model/x-ply",
    "model/x-off",
    "application/zip",
)
MASK_MEDIA_TYPES = ("image/png", "image/jpeg")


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


def _create_job_body() -> dict:
    """The multipart body of POST /v1/jobs: ``params`` is a JSON part whose schema depends on ``kind``."""
    events = "|".join(EVENTS)
    return {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["params"],
                    "properties": {
                        "kind": {"type": "string", "enum": ["texture", "images"], "default": "texture"},
                        "params": {
                            "description": "JSON: TextureJobParams (kind texture) or ImagesJobParams",
                            "anyOf": [
                                {"$ref": "#/components/schemas/TextureJobParams"},
                                {"$ref": "#/components/schemas/ImagesJobParams"},
                            ],
                        },
                        "file": {
                            "type": "string",
                            "format": "binary",
                            "description": "texture: the mesh (OBJ, a .zip bundle, GLB or glTF, PLY, "
                            "STL, OFF), within the server's limits on bytes, faces, parts and image pixels",
                        },
                        "mask": {
                            "type": "string",
                            "format": "binary",
                            "description": "images: an optional PNG or JPEG mask of at least 8 x 8 pixels "
                            "(white is the shared region), within the image pixel limit",
                        },
                        "webhook_url": {
                            "type": "string",
                            "format": "uri",
                            "pattern": "^https?://",
                            "maxLength": MAX_WEBHOOK_URL,
                            "description": "an http(s) URL whose host resolves only to public addresses "
                            "(or is on the server's allow list); 422 webhook_url_forbidden otherwise",
                        },
                        "webhook_events": {
                            "type": "string",
                            "pattern": f"^({events})(,({events}))*$",
                            "default": "terminal",
                            "description": "comma-separated: " + ",".join(EVENTS),
                        },
                    },
                    "oneOf": [
                        {
                            "properties": {
                                "kind": {"const": "texture"},
                                "params": {"$ref": "#/components/schemas/TextureJobParams"},
                                "mask": False,
                            },
                            "required": ["file"],
                        },
                        {
                            "properties": {
                                "kind": {"const": "images"},
                                "params": {"$ref": "#/components/schemas/ImagesJobParams"},
                                "file": False,
                            },
                            "required": ["kind"],
                        },
                    ],
                },
                "encoding": {
                    "params": {"contentType": "application/json"},
                    "file": {"contentType": ", ".join(MESH_MEDIA_TYPES)},
                    "mask": {"contentType": ", ".join(MASK_MEDIA_TYPES)},
                },
            }
        },
    }


@router.post(
    "/jobs",
    status_code=202,
    response_model=JobPublic,
    summary="Submit a job (multipart: file + params JSON)",
    responses={
        202: {"links": _job_links(), "headers": {"Location": {"schema": {"type": "string"}}}},
        413: {"description": "the upload is over the size limit", "model": Problem},
        415: {"description": "the file is not a mesh this service reads", "model": Problem},
        429: {"description": "rate limit or active-job cap; see Retry-After", "model": Problem},
    },
    openapi_extra={"requestBody": _create_job_body()},
)
async def create_job(
    request: Request,
    settings: SettingsDep,
    store: StoreDep,
    storage: StorageDep,
    who: PrincipalDep,
    idempotency_key: Annotated[str | None, Header(max_length=200)] = None,
) -> JSONResponse:
    retry = store.hit_rate(who.owner, settings.rate_limit_per_minute)
    if retry is not None:
        raise ProblemError(
            429,
            "rate_limited",
            f"more than {settings.rate_limit_per_minute} requests a minute",
            headers={"Retry-After": str(retry)},
        )
    if store.active_count(who.owner) >= settings.max_active_jobs_per_key:  # before a byte is read
        raise ProblemError(
            429,
            "too_many_active_jobs",
            f"at most {settings.max_active_jobs_per_key} queued or running jobs per key",
            headers={"Retry-After": "30"},
        )
    job_id = new_job_id()
    prefix = f"jobs/{job_id}/input"
    store.mark_upload(job_id)  # the sweeper leaves an upload in flight alone
    spools: list[Path] = []
    try:
        try:
            form = await parse_upload(request, storage, prefix, settings.max_upload_bytes, spools=spools)
        except UploadTooLarge as exc:
            await run_in_threadpool(storage.delete_prefix, f"jobs/{job_id}")
            raise ProblemError(413, "file_too_large", str(exc)) from None
        except BadUpload as exc:
            await run_in_threadpool(storage.delete_prefix, f"jobs/{job_id}")
            raise ProblemError(400, "bad_upload", str(exc)) from None
        try:
            return await _accept(request, settings, store, storage, who, job_id, form, idempotency_key)
        except BaseException:
            with suppress(StorageError):
                await run_in_threadpool(storage.delete_prefix, f"jobs/{job_id}")
            raise
    finally:
        for spool in spools:  # the local copies for validation go on every path
            spool.unlink(missing_ok=True)
        store.unmark_upload(job_id)


async def _accept(request, settings, store, storage, who, job_id, form, idempotency_key) -> JSONResponse:
    from engine.mesh import sniff_format

    kind = form.fields.get("kind", "texture")
    if kind not in ("texture", "images"):
        raise ProblemError(
            422,
            "invalid_request",
            f"kind must be 'texture' or 'images', got {kind[:40]!r}",
            errors=[{"field": "kind", "message": "texture or images"}],
        )
    raw = form.fields.get("params")
    if raw is None:
        raise ProblemError(
            422,
            "invalid_request",
            "the params part is missing",
            errors=[{"field": "params", "message": "required"}],
        )
    try:
        model = (TextureJobParams if kind == "texture" else ImagesJobParams).model_validate_json(raw)
    except ValidationError as exc:
        errors = [
            {
                "field": "params." + ".".join(str(p) for p in e["loc"]) if e["loc"] else "params",
                "message": e["msg"],
                "type": e["type"],
            }
            for e in exc.errors()
        ]
        raise ProblemError(422, "invalid_params", "the params are not valid", errors=errors) from None
    params = model.model_dump()
    webhook_url = form.fields.get("webhook_url") or None
    if webhook_url and len(webhook_url) > MAX_WEBHOOK_URL:
        raise ProblemError(
            422,
            "invalid_request",
            f"webhook_url is {len(webhook_url)} characters; at most {MAX_WEBHOOK_URL} are allowed",
            errors=[{"field": "webhook_url", "message": "too long"}],
        )
    events = [e.strip() for e in (form.fields.get("webhook_events") or "terminal").split(",") if e.strip()]
    if any(e not in EVENTS for e in events):
        raise ProblemError(
            422,
            "invalid_request",
            f"webhook_events must be among {EVENTS}",
            errors=[{"field": "webhook_events", "message": "unknown event"}],
        )
    if webhook_url:
        try:
            await run_in_threadpool(check_webhook_url, webhook_url, settings.webhook_hosts)
        except WebhookURLError as exc:
            raise ProblemError(
                422, "webhook_url_forbidden", str(exc), errors=[{"field": "webhook_url", "message": str(exc)}]
            ) from None

    upload = form.files[0] if form.files else None
    if kind == "texture":
        if upload is None or upload.field != "file":
            raise ProblemError(
                422,
                "invalid_request",
                "a mesh file part named 'file' is required",
                errors=[{"field": "file", "message": "required"}],
            )
        if upload.size == 0:
            raise ProblemError(
                400,
                "empty_file",
                "the uploaded file is empty",
                errors=[{"field": "file", "message": "empty"}],
            )
        if sniff_format(upload.head, upload.size) is None:
            raise ProblemError(
                415,
                "unsupported_media_type",
                "the file is not a mesh this service reads (OBJ, zip bundle, GLB/glTF, PLY, STL, OFF)",
                errors=[{"field": "file", "message": "unknown format"}],
            )
        await _validate_mesh(upload.spool, settings, job_id)
    elif upload is not None:
        if upload.field != "mask":
            raise ProblemError(
                422,
                "invalid_request",
                "an images job takes no mesh; its optional mask goes in a part named 'mask'",
                errors=[{"field": upload.field, "message": "not for images jobs"}],
            )
        await _validate_mask(upload.spool, params["resolution"], settings.max_image_pixels)

    fingerprint = hashlib.sha256(
        json.dumps(
            {
                "kind": kind,
                "params": params,
                "file": upload.sha256 if upload else None,
                "webhook": webhook_url,
            },
            sort_keys=True,
        ).encode()
    ).hexdigest()
    if idempotency_key:
        seen = store.idempotency(who.owner, idempotency_key)
        if seen is not None:
            storage.delete_prefix(f"jobs/{job_id}")  # the first request's job owns its own upload
            return _replay(request, store, seen, fingerprint)
    if store.active_count(who.owner) >= settings.max_active_jobs_per_key:
        raise ProblemError(
            429,
            "too_many_active_jobs",
            f"at most {settings.max_active_jobs_per_key} queued or running jobs per key",
            headers={"Retry-After": "30"},
        )
    if idempotency_key and not store.remember_idempotency(who.owner, idempotency_key, fingerprint, job_id):
        storage.delete_prefix(f"jobs/{job_id}")
        return _replay(request, store, store.idempotency(who.owner, idempotency_key), fingerprint)

    rec = {
        "id": job_id,
        "kind": kind,
        "owner": who.owner,
        "status": "queued",
        "created_at": now(),
        "params": params,
        "input_name": upload.filename if upload else None,
        "input_key": upload.key if upload else None,
        "progress": {"stage": "queued"},
        "attempts": 0,
        "webhook_url": webhook_url,
        "webhook_events": events,
        "fingerprint": fingerprint,
    }
    store.create(rec)
    store.add_event(job_id, "status", {"status": "queued"})
    if not enqueue_or_fail(store, settings.queue_name, job_id):
        raise ProblemError(
            503,
            "queue_unavailable",
            "the job could not be queued; it is marked failed",
            headers={"Retry-After": "5"},
        )
    prom.JOBS_SUBMITTED.labels(kind).inc()
    body = to_public(store.get(job_id), request)
    return JSONResponse(
        body.model_dump(mode="json"), status_code=202, headers={"Location": f"/v1/jobs/{job_id}"}
    )


def _replay(request: Request, store: JobStore, seen: dict, fingerprint: str) -> JSONResponse:
    if seen["fingerprint"] != fingerprint:
        raise ProblemError(
            422, "idempotency_key_reused", "this Idempotency-Key was used with a different payload"
        )
    rec = store.get(seen["job_id"])
    if rec is None:
        raise ProblemError(409, "idempotency_job_gone", "the job this Idempotency-Key created is gone")
    body = to_public(rec, request)
    return JSONResponse(
        body.model_dump(mode="json"),
        status_code=202,
        headers={"Location": f"/v1/jobs/{rec['id']}", "Idempotent-Replayed": "true"},
    )


async def _validate_mask(path, resolution: int, max_pixels: int) -> None:
    """An images job's optional file part is its mask: a PNG or JPEG (white = the shared region),
    decoded here under the pixel cap (a truncated or oversized image is refused before it is queued)."""

    def check() -> None:
        from PIL import Image, UnidentifiedImageError

        try:
            with Image.open(path) as im:
                if im.format not in ("PNG", "JPEG") or min(im.size) < 8:
                    raise ValueError(f"a {im.format} image of {im.size[0]} x {im.size[1]} pixels")
                if im.size[0] * im.size[1] > max_pixels:
                    raise ProblemError(
                        413,
                        "image_too_large",
                        f"the mask is {im.size[0]} x {im.size[1]} pixels; the limit is {max_pixels} pixels",
                        errors=[{"field": "file", "message": "too many pixels"}],
                    )
                im.load()
        except ProblemError:
            raise
        except Image.DecompressionBombError:
            raise ProblemError(
                413,
                "image_too_large",
                f"the mask has more than {max_pixels} pixels",
                errors=[{"field": "file", "message": "too many pixels"}],
            ) from None
        except ValueError as exc:
            raise ProblemError(
                415,
                "unsupported_media_type",
                f"the mask must be a PNG or JPEG of at least 8 x 8 pixels, not {exc}",
                errors=[{"field": "file", "message": "not a PNG or JPEG"}],
            ) from None
        except (UnidentifiedImageError, OSError, SyntaxError) as exc:
            raise ProblemError(
                415,
                "unsupported_media_type",
                f"the mask must be a PNG or JPEG image; it cannot be decoded ({type(exc).__name__})",
                errors=[{"field": "file", "message": "not an image"}],
            ) from None

    await run_in_threadpool(check)


async def _validate_mesh(path, settings: Settings, job_id: str) -> None:
    """Load the geometry (no texture is decoded here) under the limits; every failure is a 4xx."""
    from engine.errors import MeshError
    from engine.mesh import MeshLimits, load_mesh

    limits = MeshLimits(
        max_bytes=settings.max_upload_bytes,
        max_faces=settings.max_faces,
        max_image_pixels=settings.max_image_pixels,
        max_placements=settings.max_placements,
        textures=False,
    )
    try:
        await run_in_threadpool(load_mesh, path, limits=limits)
    except MemoryError:
        raise ProblemError(
            413,
            "file_too_large",
            "the mesh is too large to load",
            errors=[{"field": "file", "message": "too large"}],
        ) from None
    except Exception as exc:
        if not isinstance(exc, MeshError):  # a reader's own failure: logged with the job, not shown
            log.warning("job %s: the upload could not be read", job_id, exc_info=True)
            raise ProblemError(
                422,
                "parse_error",
                "the mesh file cannot be read",
                errors=[{"field": "file", "message": "unreadable"}],
            ) from None
        too_big = (
            "too_many_faces",
            "too_many_parts",
            "file_too_large",
            "bundle_too_large",
            "image_too_large",
        )
        status = 413 if exc.code in too_big else 422
        raise_with = {  # the setting that sets each limit, for whoever runs the server
            "too_many_faces": "MESHTEX_MAX_FACES",
            "too_many_parts": "MESHTEX_MAX_PLACEMENTS",
            "image_too_large": "MESHTEX_MAX_IMAGE_PIXELS",
        }
        detail = exc.message
        if exc.code in raise_with and raise_with[exc.code] not in detail:
            detail += f" (the server's {raise_with[exc.code]}; simplify the asset or ask for a higher limit)"
        raise ProblemError(
            status, exc.code, detail, errors=[{"field": "file", "message": exc.message}]
        ) from None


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
async def get_job(job_id: JobIdPath, request: Request, store: StoreDep, who: PrincipalDep) -> Response:
    # the hot polling path: asyncio Redis, no thread hops
    _check_id(job_id)
    aredis = request.app.state.aredis
    if aredis is None:
        return to_public(_job_or_404(store, job_id, who), request)
    rec, position = await store.aget_with_position(
        aredis, job_id, rq_queue(request.app.state.redis, request.app.state.settings.queue_name).key
    )
    rec = _visible(rec, job_id, who)
    return Response(json.dumps(public_dict(rec, position)), media_type="application/json")


@router.post("/jobs/{job_id}/cancel", response_model=JobPublic, summary="Cancel a job")
def cancel_job(
    job_id: JobIdPath, request: Request, settings: SettingsDep, store: StoreDep, who: PrincipalDep
) -> JobPublic:
    rec = _job_or_404(store, job_id, who)
    if rec["status"] == "queued":
        if store.transition(
            job_id,
            ["queued"],
            "canceled",
            finished_at=now(),
            error={"code": "canceled", "message": "canceled before it ran"},
        ):
            if rec.get("rq_id"):
                remove_from_queue(request.app.state.redis, settings.queue_name, rec["rq_id"])
            finish(store, job_id, "canceled")
        else:
            store.update(job_id, cancel_requested="1")
    elif rec["status"] == "running":
        store.update(job_id, cancel_requested="1")
        store.add_event(job_id, "log", {"message": "cancel requested"})
    return to_public(store.get(job_id), request)


@router.delete("/jobs/{job_id}", status_code=204, summary="Delete a job's record and artifacts")
def delete_job(job_id: JobIdPath, store: StoreDep, storage: StorageDep, who: PrincipalDep) -> Response:
    rec = _job_or_404(store, job_id, who)
    if rec["status"] in ("queued", "running"):
        store.update(job_id, cancel_requested="1")
        store.transition(job_id, ["queued"], "canceled", finished_at=now())
    store.delete(job_id, rec["owner"])
    storage.delete_prefix(f"jobs/{job_id}")
    return Response(status_code=204)


@router.get("/jobs/{job_id}/artifacts/{name}", summary="Download an artifact (ETag, Range, or a redirect)")
def get_artifact(
    job_id: JobIdPath,
    name: ArtifactName,
    request: Request,
    settings: SettingsDep,
    store: StoreDep,
    storage: StorageDep,
    who: PrincipalDep,
) -> Response:
    if name not in ARTIFACTS:
        raise ProblemError(
            404, "artifact_not_found", f"no artifact named {name[:80]!r}; known: {sorted(ARTIFACTS)}"
        )
    rec = _job_or_404(store, job_id, who)
    if name not in (rec.get("artifacts") or []):
        raise ProblemError(404, "artifact_not_found", f"job {job_id} has no {name} (status {rec['status']})")
    key = f"jobs/{job_id}/out/{name}"
    try:
        info = storage.info(key)
    except StorageUnavailable:
        raise
    except StorageError:
        raise ProblemError(404, "artifact_not_found", f"{name} is gone from storage") from None
    if settings.artifact_redirect:
        url = storage.presigned_url(key, settings.presign_expiry_s, name)
        if url is not None:
            return Response(status_code=307, headers={"Location": url, "Cache-Control": "no-store"})
    etag = f'"{info.etag}"'
    headers = {
        "ETag": etag,
        "Accept-Ranges": "bytes",
        "Content-Disposition": f'attachment; filename="{name}"',
    }
    if request.headers.get("if-none-match") == etag:
        return Response(status_code=304, headers={"ETag": etag})
    start, end = 0, info.size - 1
    status = 200
    wanted = request.headers.get("range")
    if wanted and request.headers.get("if-range", etag) == etag:
        span = _byte_range(wanted, info.size)
        if span is None:
            raise ProblemError(
                416,
                "range_not_satisfiable",
                f"{wanted[:40]!r} is outside the {info.size} bytes of {name}",
                headers={"Content-Range": f"bytes */{info.size}"},
            )
        start, end = span
        status = 206
        headers["Content-Range"] = f"bytes {start}-{end}/{info.size}"
    headers["Content-Length"] = str(end - start + 1)

    def body():
        with storage.reader(key) as fh:
            fh.seek(start)
            left = end - start + 1
            while left > 0:
                chunk = fh.read(min(1 << 20, left))
                if not chunk:
                    break
                left -= len(chunk)
                yield chunk

    return StreamingResponse(body(), status_code=status, media_type=ARTIFACTS[name], headers=headers)


def _byte_range(header: str, size: int) -> tuple[int, int] | None:
    """(first, last) byte of a single ``bytes=a-b`` / ``a-`` / ``-n`` range, or None if unsatisfiable;
    several ranges are answered with the first (a client may always get less than it asked)."""
    unit, _, spec = header.partition("=")
    if unit.strip() != "bytes" or not spec:
        return None
    first, _, last = spec.split(",")[0].strip().partition("-")
    try:
        if first == "":
            n = int(last)
            return (max(0, size - n), size - 1) if n > 0 and size else None
        a = int(first)
        b = int(last) if last else size - 1
    except ValueError:
        return None
    if a >= size or b < a:
        return None
    return a, min(b, size - 1)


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


@router.get(
    "/jobs/{job_id}/events",
    summary="Server-Sent Events of a job (resumable with Last-Event-ID)",
    response_class=StreamingResponse,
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
    job_id: JobIdPath,
    request: Request,
    settings: SettingsDep,
    store: StoreDep,
    who: PrincipalDep,
) -> StreamingResponse:
    _job_or_404(store, job_id, who)
    given = (request.headers.get("last-event-id"), request.query_params.get("last_event_id"))
    if any(value is not None and not _valid_stream_id(value) for value in given):
        raise ProblemError(422, "invalid_last_event_id", "Last-Event-ID must be an id this server sent")
    after = given[0] or given[1] or "0-0"
    slot = request.app.state.streams.acquire(who.owner)  # check and count in one step (no await between)
    if slot is None:
        raise ProblemError(
            503,
            "too_many_streams",
            f"too many event streams are open (at most {settings.max_event_streams}, "
            f"{settings.max_event_streams_per_key} per key); poll GET /v1/jobs/{{id}} or retry",
            headers={"Retry-After": "5"},
        )
    return StreamingResponse(
        _Released(_event_stream(request, store, settings, job_id, after), slot),
        media_type="text/event-stream",
        headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
    )


class StreamSlots:
    """Open event streams, counted in all and per key. ``acquire`` checks and counts in one step; the
    event loop runs it without an await in between, so concurrent opens cannot all pass the check."""

    def __init__(self, total: int, per_key: int) -> None:
        self.total, self.per_key = total, per_key
        self.open = 0
        self.by_key: dict[str, int] = {}

    def acquire(self, owner: str):
        if self.open >= self.total or self.by_key.get(owner, 0) >= self.per_key:
            return None
        self.open += 1
        self.by_key[owner] = self.by_key.get(owner, 0) + 1
        released = False

        def release() -> None:
            nonlocal released
            if not released:
                released = True
                self.open -= 1
                self.by_key[owner] -= 1
                if not self.by_key[owner]:
                    del self.by_key[owner]

        return release


class _Released:
    """An async iterator that frees its stream slot when it ends, is closed, or is dropped unstarted."""

    def __init__(self, inner, release) -> None:
        self.inner, self.release = inner, release

    def __aiter__(self):
        return self

    async def __anext__(self):
        try:
            return await self.inner.__anext__()
        except BaseException:
            self.release()
            raise

    async def aclose(self) -> None:
        self.release()
        await self.inner.aclose()

    def __del__(self) -> None:
        self.release()


def _valid_cursor(cursor: str) -> bool:
    """``<finite score>:<job uuid>`` as :meth:`JobStore.list` issues it."""
    return re.fullmatch(CURSOR_PATTERN, cursor) is not None


def _valid_stream_id(text: str) -> bool:
    return re.fullmatch(STREAM_ID_PATTERN, text) is not None


async def _event_stream(request: Request, store: JobStore, settings: Settings, job_id: str, after: str):
    areader = request.app.state.stream_redis
    last_ping = opened = time.monotonic()
    prom.SSE_OPEN.inc()
    try:
        yield "retry: 2000\n\n"
        while True:
            if await request.is_disconnected() or time.monotonic() - opened >= settings.sse_max_s:
                return
            entries = await _read_events(areader, store, job_id, after, settings)
            for eid, kind, data in entries:
                after = eid
                if kind == "terminal":
                    rec = store.get(job_id)
                    data = to_public(rec, request).model_dump(mode="json") if rec else data
                yield f"id: {eid}\nevent: {kind}\ndata: {json.dumps(data)}\n\n"
                if kind == "terminal":
                    return
            if not entries:
                rec = store.get(job_id)
                if rec is None:
                    return
                if rec["status"] in TERMINAL and not await _read_events(
                    areader, store, job_id, after, settings, block=False
                ):
                    return
                if time.monotonic() - last_ping >= settings.sse_ping_s:
                    last_ping = time.monotonic()
                    yield ": ping\n\n"
    finally:
        prom.SSE_OPEN.dec()


async def _read_events(
    areader, store: JobStore, job_id: str, after: str, settings: Settings, block: bool = True
):
    key = store.k_events(job_id)
    if areader is not None and block:
        res = await areader.xread({key: after}, count=100, block=int(min(settings.sse_ping_s, 5.0) * 1000))
    elif areader is not None:
        res = await areader.xread({key: after}, count=100)
    else:
        res = None
    if areader is None:
        res = store.r.xread({key: after}, count=100)
        if not res and block:
            await asyncio.sleep(0.2)
    out = []
    for _stream, items in res or []:
        for eid, fields in items:
            f = {
                (k.decode() if isinstance(k, bytes) else k): (v.decode() if isinstance(v, bytes) else v)
                for k, v in fields.items()
            }
            out.append((eid.decode() if isinstance(eid, bytes) else eid, f["type"], json.loads(f["data"])))
    return out


@router.get("/models", response_model=ModelList, summary="Backends and whether a live worker can run each")
def list_models(store: StoreDep, who: PrincipalDep) -> ModelList:
    workers = store.live_workers()
    out = []
    for name in ("sd2-depth", "tiny", "oracle"):
        able = [w for w in workers if (w.get("models") or {}).get(name)]
        detail = (
            f"{len(able)} live worker(s)"
            if able
            else ("no live worker" if not workers else "not on any worker")
        )
        out.append(ModelInfo(name=name, available=bool(able), detail=detail))
    return ModelList(items=out)


# --------------------------------------------------------------------------------------------------
# the app


def create_app(settings: Settings, *, redis=None, aredis=None) -> FastAPI:
    """Build the app. ``redis``: a sync client (a fakeredis one in embedded mode); ``aredis``: an asyncio
    client for event streams, or None to poll with the sync one."""
    settings.check_safety()
    if redis is None:
        import redis as redis_lib
        import redis.asyncio as aredis_lib

        redis = redis_lib.Redis.from_url(settings.redis_url)
        aredis = aredis_lib.Redis.from_url(settings.redis_url, max_connections=256)
        # each open event stream holds one connection for its blocking read: its own pool, so that
        # streams can never take the connections that status polls need
        stream_redis = aredis_lib.Redis.from_url(
            settings.redis_url, max_connections=settings.max_event_streams
        )
    else:
        stream_redis = aredis

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        try:
            await run_in_threadpool(app.state.storage.check)
        except StorageError as exc:  # the API starts (and /readyz says why it is not ready)
            log.error(
                "storage check failed for MESHTEX_STORAGE_URL=%s (S3: AWS_ENDPOINT_URL, AWS_ACCESS_KEY_ID, "
                "AWS_SECRET_ACCESS_KEY, AWS_REGION): %s",
                settings.storage_url,
                exc,
            )
        stop = asyncio.Event()
        task = asyncio.create_task(_reaper(app, stop))
        try:
            yield
        finally:
            stop.set()
            task.cancel()

    app = FastAPI(
        title="meshtex",
        version="0.1.0",
        summary="Text-to-texture for existing 3D meshes",
        description=_limits_text(settings),
        lifespan=lifespan,
        responses={
            "4XX": {
                "description": "problem+json with a stable code",
                "content": {PROBLEM: {"schema": {"$ref": "#/components/schemas/Problem"}}},
            },
            "503": {
                "description": "Redis or the object store is unavailable; see Retry-After",
                "content": {PROBLEM: {"schema": {"$ref": "#/components/schemas/Problem"}}},
            },
        },
    )
    app.state.settings = settings
    app.state.redis = redis
    app.state.aredis = aredis
    app.state.stream_redis = stream_redis
    app.state.streams = StreamSlots(settings.max_event_streams, settings.max_event_streams_per_key)
    app.state.store = JobStore(
        redis, prefix=settings.key_prefix, ttl_s=settings.job_ttl_s, events_max_len=settings.events_max_len
    )
    app.state.storage = open_storage(settings.storage_url, block_size=settings.storage_part_bytes)
    _cap_pillow(settings.max_image_pixels)
    app.state.keys = settings.key_table
    app.add_exception_handler(ProblemError, problem_handler)
    app.add_exception_handler(StorageUnavailable, storage_handler)
    from redis.exceptions import ConnectionError as RedisConnectionError
    from redis.exceptions import TimeoutError as RedisTimeoutError

    app.add_exception_handler(RedisConnectionError, redis_handler)
    app.add_exception_handler(RedisTimeoutError, redis_handler)
    app.add_exception_handler(RequestValidationError, validation_handler)
    app.add_exception_handler(StarletteHTTPException, http_handler)
    app.add_exception_handler(Exception, unhandled_handler)
    if settings.cors_list:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=settings.cors_list,
            allow_methods=["*"],
            allow_headers=["*"],
            expose_headers=["Location", "ETag"],
        )
    prom.install(app)
    app.include_router(router)
    app.add_middleware(SecurityHeaders, csp=_dashboard_csp())

    @app.get("/healthz", response_model=Health, summary="The process is up")
    def healthz() -> Health:
        return Health(status="ok")

    @app.get(
        "/readyz",
        response_model=Health,
        summary="Redis, storage and a live worker with its model",
        responses={503: {"model": Health, "description": "not ready: checks says what is missing"}},
    )
    def readyz() -> JSONResponse:
        checks: dict[str, str] = {}
        ok = True
        try:
            app.state.redis.ping()
            checks["redis"] = "ok"
        except Exception as exc:  # the detail goes to the log, not to whoever asks
            log.warning("readyz: redis: %s", exc)
            ok, checks["redis"] = False, "unavailable"
        try:
            app.state.storage.check()
            checks["storage"] = "ok"
        except Exception as exc:
            log.warning("readyz: storage: %s", exc)
            ok, checks["storage"] = False, "unavailable"
        try:
            workers = [w for w in app.state.store.live_workers() if w.get("model_loaded")]
            checks["workers"] = f"{len(workers)} live with a model loaded"
        except Exception:  # Redis is down: already said above
            workers, checks["workers"] = [], "unknown"
        ok = ok and bool(workers)
        body = Health(status="ready" if ok else "not ready", checks=checks)
        return JSONResponse(body.model_dump(), status_code=200 if ok else 503)

    @app.get("/metrics", summary="Prometheus metrics", response_class=Response)
    async def metrics(request: Request) -> Response:
        if settings.metrics_require_key:
            key = request.headers.get("x-api-key")
            auth = request.headers.get("authorization") or ""
            if key is None and auth.lower().startswith("bearer "):
                key = auth[7:].strip()
            principal_for(request, key)
        return await run_in_threadpool(
            prom.render, app.state.store, rq_queue(app.state.redis, settings.queue_name)
        )

    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")

    def openapi_with_params() -> dict:
        # the params part of POST /v1/jobs is JSON inside multipart: publish its schemas too
        if app.openapi_schema is None:
            from fastapi.openapi.utils import get_openapi

            schema = get_openapi(
                title=app.title,
                version=app.version,
                summary=app.summary,
                description=app.description,
                routes=app.routes,
            )
            components = schema.setdefault("components", {}).setdefault("schemas", {})
            for model in (TextureJobParams, ImagesJobParams, Problem):
                ref = "#/components/schemas/{model}"
                components[model.__name__] = model.model_json_schema(ref_template=ref)
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi_with_params

    @app.get("/", response_class=HTMLResponse, include_in_schema=False)
    def index() -> FileResponse:
        return FileResponse(STATIC_DIR / "index.html", media_type="text/html")

    return app


def _limits_text(settings: Settings) -> str:
    """The limits this server enforces, for the spec (the published openapi.yaml shows the defaults)."""
    return (
        "Every error is application/problem+json with a stable `code`.\n\n"
        "Limits (settings, `MESHTEX_*`; the values of this server):\n"
        f"- upload: at most {settings.max_upload_bytes} bytes (413 file_too_large)\n"
        f"- faces: at most {settings.max_faces} after placing every node (413 too_many_faces)\n"
        f"- placed primitives: at most {settings.max_placements} (413 too_many_parts)\n"
        f"- decoded image pixels: at most {settings.max_image_pixels} per texture or mask "
        "(413 image_too_large)\n"
        f"- queued or running jobs per key: {settings.max_active_jobs_per_key} (429 too_many_active_jobs)\n"
        f"- requests a minute per key on POST /v1/jobs: {settings.rate_limit_per_minute} (429 rate_limited)\n"
        f"- a job runs at most {settings.job_timeout_s} s and its record is kept {settings.job_ttl_s} s\n"
        f"- event streams: {settings.max_event_streams} open, {settings.max_event_streams_per_key} per key "
        f"(503 too_many_streams); each ends after {settings.sse_max_s:g} s (reconnect with Last-Event-ID)"
    )


def _dashboard_csp() -> str:
    """Self only; the page's one inline script (its import map) is allowed by its hash."""
    import base64
    import re as _re

    html = (STATIC_DIR / "index.html").read_text()
    hashes = [
        "'sha256-" + base64.b64encode(hashlib.sha256(body.encode()).digest()).decode() + "'"
        for body in _re.findall(r"<script[^>]*>(.*?)</script>", html, flags=_re.S)
        if body.strip()
    ]
    return (
        f"default-src 'self'; script-src 'self' {' '.join(hashes)}; style-src 'self'; "
        "img-src 'self' blob: data:; connect-src 'self' blob:; object-src 'none'; base-uri 'none'; "
        "frame-ancestors 'none'; form-action 'self'"
    )


class SecurityHeaders:
    """Pure ASGI (streams, SSE included, pass through untouched): every response says nosniff, no
    framing, no referrer; the dashboard's CSP allows its own origin only."""

    def __init__(self, app, csp: str) -> None:
        self.app = app
        self.headers = [
            (b"x-content-type-options", b"nosniff"),
            (b"x-frame-options", b"DENY"),
            (b"referrer-policy", b"no-referrer"),
            (b"content-security-policy", csp.encode()),
        ]

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def with_headers(message) -> None:
            if message["type"] == "http.response.start":
                message["headers"] = list(message.get("headers", [])) + self.headers
            await send(message)

        await self.app(scope, receive, with_headers)


def _cap_pillow(max_pixels: int) -> None:
    """Pillow refuses (DecompressionBombError) images past twice this; ours refuse past it."""
    from PIL import Image

    Image.MAX_IMAGE_PIXELS = max_pixels


async def _reaper(app: FastAPI, stop: asyncio.Event) -> None:
    """Requeue the jobs of lost workers; now and then, remove stored objects no record owns."""
    settings: Settings = app.state.settings
    next_sweep = time.monotonic() + settings.sweep_interval_s
    while not stop.is_set():
        try:
            await run_in_threadpool(
                reap_lost_jobs, app.state.store, settings.queue_name, settings.max_attempts
            )
        except Exception:  # pragma: no cover - logged, the loop goes on
            log.exception("reaper pass failed")
        if time.monotonic() >= next_sweep:
            next_sweep = time.monotonic() + settings.sweep_interval_s
            try:
                removed = await run_in_threadpool(sweep_orphans, app.state.store, app.state.storage)
                if removed:
                    log.info("sweeper removed the stored objects of %d jobs without a record", removed)
            except Exception:  # pragma: no cover - logged, the loop goes on
                log.exception("sweeper pass failed")
        with suppress(TimeoutError):
            await asyncio.wait_for(stop.wait(), timeout=settings.worker_heartbeat_s)


__all__ = ["create_app", "problem_response", "to_public"]
