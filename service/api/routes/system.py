"""The service itself: health, readiness, metrics, the models and the dashboard page."""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

from fastapi import APIRouter, Request
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, Response
from starlette.concurrency import run_in_threadpool

from engine.registry import BACKENDS
from service.api import metrics as prom
from service.api.deps import PrincipalDep, SettingsDep, StoreDep, presented_key, principal_for
from service.domain.queue import rq_queue
from service.domain.schemas import Health, ModelInfo, ModelList

log = logging.getLogger("meshtex")
STATIC_DIR = Path(__file__).resolve().parent.parent / "static"

router = APIRouter(prefix="/v1")
root = APIRouter()


@router.get("/models", response_model=ModelList, summary="Backends and whether a live worker can run each")
def list_models(store: StoreDep, who: PrincipalDep) -> ModelList:
    workers = store.live_workers()
    out = []
    for name, spec in BACKENDS.items():
        able = [w for w in workers if (w.get("models") or {}).get(name)]
        detail = (
            f"{len(able)} live worker(s)"
            if able
            else ("no live worker" if not workers else "not on any worker")
        )
        out.append(
            ModelInfo(
                name=name,
                available=bool(able),
                detail=detail,
                description=spec.description,
                capabilities=sorted(spec.capabilities),
            )
        )
    return ModelList(items=out)


@root.get("/healthz", response_model=Health, summary="The process is up")
async def healthz() -> Health:
    return Health(status="ok")


@root.get(
    "/readyz",
    response_model=Health,
    summary="Redis, storage and a live worker with its model",
    responses={503: {"model": Health, "description": "not ready: checks says what is missing"}},
)
def readyz(request: Request) -> JSONResponse:
    state = request.app.state
    cached = getattr(state, "ready_cache", None)
    if cached is not None and time.monotonic() < cached[0]:
        return JSONResponse(cached[1], status_code=cached[2])
    # one probe at a time: while one runs, callers that have an older answer get it rather than wait
    if not _READY_LOCK.acquire(blocking=cached is None):
        return JSONResponse(cached[1], status_code=cached[2])
    try:
        cached = getattr(state, "ready_cache", None)
        if cached is not None and time.monotonic() < cached[0]:  # another caller just probed
            return JSONResponse(cached[1], status_code=cached[2])
        body, code = _readiness(state)
        # a "not ready" is kept for a second at most: a service coming up is seen ready promptly
        window = state.settings.ready_cache_s
        keep = window if code == 200 else min(window, NOT_READY_CACHE_S)
        state.ready_cache = (time.monotonic() + keep, body, code)
    finally:
        _READY_LOCK.release()
    return JSONResponse(body, status_code=code)


_READY_LOCK = threading.Lock()
NOT_READY_CACHE_S = 1.0
# maxmemory policies that never evict a key: job records, queues and streams must not vanish
NO_EVICTION = ("noeviction",)
_WARNED: set[str] = set()


def _readiness(state) -> tuple[dict, int]:
    checks: dict[str, str] = {}
    ok = True
    try:
        state.redis.ping()
        checks["redis"] = "ok"
    except Exception as exc:  # the detail goes to the log, not to whoever asks
        log.warning("readyz: redis: %s", exc)
        ok, checks["redis"] = False, "unavailable"
    if ok:
        warning = eviction_warning(state.redis)
        if warning:
            checks["redis_eviction"] = warning
    try:
        state.storage.check()
        checks["storage"] = "ok"
    except Exception as exc:
        log.warning("readyz: storage: %s", exc)
        ok, checks["storage"] = False, "unavailable"
    prep = state.settings.prep_queue_name
    try:
        live = state.store.live_workers()
        workers = [w for w in live if w.get("model_loaded")]
        checks["workers"] = f"{len(workers)} live with a model loaded"
        if prep:  # texture jobs start on the preparation queue: someone must serve it
            preparing = [w for w in live if prep in (w.get("queues") or [])]
            checks["prep_workers"] = f"{len(preparing)} live serving {prep}"
            workers = workers if preparing else []
    except Exception:  # Redis is down: already said above
        workers, checks["workers"] = [], "unknown"
    ok = ok and bool(workers)
    body = Health(status="ready" if ok else "not ready", checks=checks)
    return body.model_dump(), 200 if ok else 503


def eviction_warning(redis) -> str | None:
    """A warning when the job Redis may evict keys (maxmemory-policy other than noeviction): under
    memory pressure it would drop job records and queue entries. None when the policy is noeviction
    or cannot be read (managed Redis often refuses CONFIG)."""
    try:
        found = redis.config_get("maxmemory-policy") or {}
    except Exception:
        return None
    found = {(k.decode() if isinstance(k, bytes) else k): v for k, v in found.items()}
    policy = found.get("maxmemory-policy")
    if isinstance(policy, bytes):
        policy = policy.decode()
    if not policy or policy in NO_EVICTION:
        return None
    if policy not in _WARNED:  # once per process and policy, not on every probe
        _WARNED.add(policy)
        log.warning("readyz: the job Redis has maxmemory-policy %s; set noeviction", policy)
    return f"warning: maxmemory-policy is {policy}; set noeviction (evictions lose job records)"


@root.get("/metrics", summary="Prometheus metrics", response_class=Response)
async def metrics(request: Request, settings: SettingsDep, store: StoreDep) -> Response:
    if settings.metrics_require_key:
        principal_for(request, presented_key(request))
    return await run_in_threadpool(prom.render, store, rq_queue(request.app.state.redis, settings.queue_name))


@root.get("/", response_class=HTMLResponse, include_in_schema=False)
async def index() -> FileResponse:
    return FileResponse(STATIC_DIR / "index.html", media_type="text/html")
