"""The app factory: the wiring of the settings, Redis, storage, the routes, the error handlers, the
security headers and the background reaper.

Routes raise :class:`ProblemError`; domain code raises its own exceptions. No torch here: the service
enqueues ``worker.tasks.run_job`` by dotted path with the job id.
"""

from __future__ import annotations

import asyncio
import gc
import hashlib
import logging
import time
from collections.abc import Callable
from contextlib import AbstractAsyncContextManager, asynccontextmanager, suppress
from urllib.parse import urlsplit

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import FileResponse, Response
from fastapi.routing import APIRoute
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match, Mount
from starlette.staticfiles import StaticFiles

from service.api import metrics as prom
from service.api.deps import get_principal, security_schemes
from service.api.problems import (
    PROBLEM,
    ProblemError,
    http_handler,
    install_redis_refusals,
    problem_handler,
    redis_handler,
    storage_handler,
    unhandled_handler,
    validation_handler,
)
from service.api.routes import artifacts, events, inspect, jobs, system
from service.api.routes.system import STATIC_DIR
from service.api.slots import Slots
from service.api.validation import MASK_TARGET, REFERENCE_TARGET, MeshParser, ParseLimits
from service.domain.queue import (
    reap_lost_jobs,
    rq_queue,
    sweep_orphans,
)
from service.domain.schemas import (
    ImagesJobParams,
    Problem,
    TextureJobParams,
)
from service.domain.scratch import sweep_leftovers
from service.domain.settings import Settings
from service.domain.storage import StorageError, StorageUnavailable, open_storage
from service.domain.store import JobStore

log = logging.getLogger("meshtex")
ROUTERS = (jobs.router, inspect.router, artifacts.router, events.router, system.router, system.root)
EVENT_STREAM = "text/event-stream"


# --------------------------------------------------------------------------------------------------
# the app


def create_app(settings: Settings, *, redis=None, aredis=None) -> FastAPI:
    """Build the app. ``redis``: a sync client (a fakeredis one in embedded mode); ``aredis``: an asyncio
    client for event streams, or None to poll with the sync one."""
    settings.check_safety()
    redis, aredis, stream_redis = _redis_clients(settings, redis, aredis)
    app = FastAPI(
        title="meshtex",
        version="0.1.0",
        summary="Text-to-texture for existing 3D meshes",
        description=_limits_text(settings),
        lifespan=_lifespan(settings),
        docs_url=None,  # /docs is served below from the vendored Swagger UI; the CDN pages are off
        redoc_url=None,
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
    _init_state(app, settings, redis, aredis, stream_redis)
    _cap_pillow(settings.max_image_pixels)
    app.state.keys = settings.key_table
    _install_exception_handlers(app)
    _install_middleware_and_routes(app, settings)
    _install_openapi(app)

    return app


def _redis_clients(settings: Settings, redis, aredis) -> tuple:
    """The sync client, the asyncio one and the event streams' asyncio one: those given (the streams
    share ``aredis``), or, when ``redis`` is None, new ones for ``settings.redis_url``."""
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
    return redis, aredis, stream_redis


def _lifespan(settings: Settings) -> Callable[[FastAPI], AbstractAsyncContextManager[None]]:
    """The app's lifespan: check the storage, start the uploads' parser, sweep what killed processes
    left, freeze the start-up objects out of the collector's sight, and run the reaper until shutdown."""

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
        await run_in_threadpool(app.state.parser.start)  # the uploads' fork server imports its readers
        with suppress(Exception):  # what killed processes left (spools, scratch, .part files) goes first
            await run_in_threadpool(sweep_leftovers, app.state.storage)
        # what start-up made (modules, routes, schemas) lives as long as the process: out of the
        # collector's sight, so that a full collection under load does not walk it and stall the loop
        gc.collect()  # nothing cyclic that is already garbage gets frozen with them
        gc.freeze()
        stop = asyncio.Event()
        task = asyncio.create_task(_reaper(app, stop))
        try:
            yield
        finally:
            stop.set()
            task.cancel()

    return lifespan


def _init_state(app: FastAPI, settings: Settings, redis, aredis, stream_redis) -> None:
    """``app.state``: the settings, the Redis clients and queue keys, the slots, the mesh parser, the job
    store and the object store."""
    app.state.settings = settings
    app.state.redis = redis
    app.state.aredis = aredis
    app.state.stream_redis = stream_redis
    app.state.queue_key = rq_queue(redis, settings.queue_name).key  # RQ's own name for it, asked once
    app.state.prep_queue = (
        (settings.prep_queue_name, rq_queue(redis, settings.prep_queue_name).key)
        if settings.prep_queue_name
        else None
    )
    app.state.streams = Slots(settings.max_event_streams, settings.max_event_streams_per_key)
    app.state.validations = Slots(settings.max_validations, settings.max_validations_per_key)
    # uploads in flight: one count per key and one per client address (a Slots keyed by address)
    unbounded = 1 << 30
    app.state.uploads_by_key = Slots(unbounded, settings.max_uploads_per_key)
    app.state.uploads_by_address = Slots(unbounded, settings.max_uploads_per_address)
    parse_limits = ParseLimits(
        settings.validation_memory_bytes, settings.validation_cpu_s, settings.validation_timeout_s
    )
    app.state.parser = MeshParser(parse_limits)
    app.state.mask_parser = MeshParser(parse_limits, target=MASK_TARGET)
    app.state.reference_parser = MeshParser(parse_limits, target=REFERENCE_TARGET)
    app.state.store = JobStore(
        redis, prefix=settings.key_prefix, ttl_s=settings.job_ttl_s, events_max_len=settings.events_max_len
    )
    app.state.storage = open_storage(settings.storage_url, block_size=settings.storage_part_bytes)


def _install_exception_handlers(app: FastAPI) -> None:
    """Every error as problem+json: ours, the object store's and Redis's (503), validation, HTTP, 405
    (with a full ``Allow``) and, last, anything unhandled."""
    app.add_exception_handler(ProblemError, problem_handler)
    app.add_exception_handler(StorageUnavailable, storage_handler)
    from redis.exceptions import ConnectionError as RedisConnectionError
    from redis.exceptions import TimeoutError as RedisTimeoutError

    app.add_exception_handler(RedisConnectionError, redis_handler)
    app.add_exception_handler(RedisTimeoutError, redis_handler)
    install_redis_refusals(app)  # OOM, READONLY and other transient Redis replies: 503
    app.add_exception_handler(RequestValidationError, validation_handler)
    app.add_exception_handler(StarletteHTTPException, http_handler)
    app.add_exception_handler(405, method_not_allowed)
    app.add_exception_handler(Exception, unhandled_handler)


def _install_middleware_and_routes(app: FastAPI, settings: Settings) -> None:
    """CORS (when origins are set), the metrics, the routers, the security headers, the static files
    and /docs, in that order."""
    if settings.cors_list:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=settings.cors_list,
            allow_methods=["*"],
            allow_headers=["*"],
            expose_headers=["Location", "ETag"],
        )
    prom.install(app)
    for routes in ROUTERS:
        app.include_router(routes)
    app.add_middleware(SecurityHeaders, csp=_dashboard_csp(_redirect_origins(settings, app.state.storage)))

    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")

    @app.get("/docs", include_in_schema=False)
    async def docs() -> FileResponse:
        """Swagger UI over /openapi.json, every asset from /static (the CSP allows no other origin)."""
        return FileResponse(STATIC_DIR / "docs.html", media_type="text/html")


def _install_openapi(app: FastAPI) -> None:
    """``app.openapi``: FastAPI's spec, built once, with the params' schemas, the security schemes and
    each operation's requirement, and no ``itemSchema`` on event streams."""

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
                published = model.model_json_schema(ref_template=ref)
                for name, nested in published.pop("$defs", {}).items():  # e.g. Variant, referenced above
                    components.setdefault(name, nested)
                components[model.__name__] = published
            schemes, requirement = security_schemes()  # declared here, not solved per request
            schema["components"]["securitySchemes"] = schemes
            for route in (r for routes in ROUTERS for r in routes.routes):
                if isinstance(route, APIRoute) and route.include_in_schema and _takes_caller(route.dependant):
                    for method in route.methods:
                        ops = schema["paths"][route.path_format]
                        ops[method.lower()] = _with_security(ops[method.lower()], requirement)
            for path in schema["paths"].values():  # the spec is OpenAPI 3.1, which has no itemSchema
                for op in path.values():
                    sse = op.get("responses", {}).get("200", {}).get("content", {}).get(EVENT_STREAM)
                    if sse:
                        sse.pop("itemSchema", None)
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi_with_params


async def method_not_allowed(request: Request, exc: StarletteHTTPException) -> Response:
    """405 with an ``Allow`` that lists every method of the path: Starlette's lists only those of the
    one route it tried, and a path such as /v1/jobs has a route per method."""
    routes = [r for r in request.app.router.routes if not isinstance(r, Mount)]  # a mount takes any
    methods = []
    for method in HTTP_METHODS:  # the router's own matching (included routers too), method by method
        scope = {**_bare_scope(request.scope), "method": method}
        if any(route.matches(scope)[0] == Match.FULL for route in routes):
            methods.append(method)
    if methods:
        exc = StarletteHTTPException(
            405, exc.detail, headers={**(exc.headers or {}), "Allow": ", ".join(methods)}
        )
    return await http_handler(request, exc)


HTTP_METHODS = ("DELETE", "GET", "HEAD", "OPTIONS", "PATCH", "POST", "PUT", "TRACE")


def _bare_scope(scope) -> dict:
    """The request's scope as the router first saw it: none of what a partial match added to it."""
    keep = ("type", "asgi", "http_version", "scheme", "server", "client", "root_path", "path", "raw_path")
    return {k: scope[k] for k in (*keep, "query_string", "headers", "app") if k in scope}


def _with_security(op: dict, requirement: list[dict]) -> dict:
    """``op`` with its security requirement where FastAPI puts it: before the parameters, if any."""
    security = [{name: list(scopes) for name, scopes in r.items()} for r in requirement]
    if "parameters" not in op:
        return {**op, "security": security}
    out = {}
    for key, value in op.items():
        if key == "parameters":
            out["security"] = security
        out[key] = value
    return out


def _takes_caller(dependant) -> bool:
    return any(d.call is get_principal or _takes_caller(d) for d in dependant.dependencies)


def _limits_text(settings: Settings) -> str:
    """The limits this server enforces, for the spec (the published openapi.yaml shows the defaults)."""
    return (
        "Every error is application/problem+json with a stable `code`.\n\n"
        "Limits (settings, `MESHTEX_*`; the values of this server):\n"
        f"- upload: at most {settings.max_upload_bytes} bytes (413 file_too_large)\n"
        f"- faces: at most {settings.max_faces} after placing every node (413 too_many_faces)\n"
        f"- placed primitives: at most {settings.max_placements} (413 too_many_parts)\n"
        f"- materials of a mesh: at most {settings.max_materials} (413 too_many_materials)\n"
        f"- decoded image pixels: at most {settings.max_image_pixels} per texture or mask "
        "(413 image_too_large)\n"
        f"- queued or running jobs per key: {settings.max_active_jobs_per_key} (429 too_many_active_jobs)\n"
        f"- uploads read at once: {settings.max_uploads_per_key} per key, {settings.max_uploads_per_address} "
        "per client address (429 too_many_uploads)\n"
        f"- kept per key: {settings.max_records_per_key} job records, {settings.max_stored_bytes_per_key} "
        "bytes in the store (429 quota_exceeded)\n"
        "- a job's memory, estimated from its params and its mesh's materials, must fit a worker's "
        "budget (422 over_memory_budget)\n"
        f"- requests a minute per key on POST /v1/jobs: {settings.rate_limit_per_minute} (429 rate_limited)\n"
        f"- a job runs at most {settings.job_timeout_s} s and its record is kept {settings.job_ttl_s} s\n"
        f"- event streams: {settings.max_event_streams} open, {settings.max_event_streams_per_key} per key "
        f"(503 too_many_streams); each ends after {settings.sse_max_s:g} s (reconnect with Last-Event-ID)"
    )


def _redirect_origins(settings: Settings, storage) -> list[str]:
    """The object store's origin when artifacts are redirects to presigned URLs: the dashboard's
    fetches follow them there (signing is local; nothing is sent)."""
    if not settings.artifact_redirect:
        return []
    try:
        url = storage.presigned_url("jobs/csp/out/probe", 60, "probe")
    except StorageError:
        return []
    parts = urlsplit(url or "")
    return [f"{parts.scheme}://{parts.netloc}"] if parts.scheme in ("http", "https") and parts.netloc else []


def _dashboard_csp(origins: list[str] | None = None) -> str:
    """Self only (and the object store's origin, for redirected artifacts); the page's one inline
    script (its import map) is allowed by its hash."""
    import base64
    import re as _re

    html = (STATIC_DIR / "index.html").read_text()
    hashes = [
        "'sha256-" + base64.b64encode(hashlib.sha256(body.encode()).digest()).decode() + "'"
        for body in _re.findall(r"<script[^>]*>(.*?)</script>", html, flags=_re.S)
        if body.strip()
    ]
    extra = "".join(f" {origin}" for origin in origins or [])
    return (
        f"default-src 'self'; script-src 'self' {' '.join(hashes)}; style-src 'self'; "
        f"img-src 'self' blob: data:{extra}; connect-src 'self' blob:{extra}; object-src 'none'; "
        "base-uri 'none'; frame-ancestors 'none'; form-action 'self'"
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
                reap_lost_jobs,
                app.state.store,
                settings.queue_name,
                settings.max_attempts,
                stale_s=settings.reap_stale_s,
            )
        except Exception:  # pragma: no cover - logged, the loop goes on
            log.exception("reaper pass failed")
        if time.monotonic() >= next_sweep:
            next_sweep = time.monotonic() + settings.sweep_interval_s
            try:
                removed = await run_in_threadpool(
                    sweep_orphans, app.state.store, app.state.storage, min_age_s=settings.sweep_min_age_s
                )
                if removed:
                    log.info("sweeper removed the stored objects of %d jobs without a record", removed)
                await run_in_threadpool(sweep_leftovers, app.state.storage)
            except Exception:  # pragma: no cover - logged, the loop goes on
                log.exception("sweeper pass failed")
        with suppress(TimeoutError):
            await asyncio.wait_for(stop.wait(), timeout=settings.worker_heartbeat_s)


__all__ = ["create_app"]
