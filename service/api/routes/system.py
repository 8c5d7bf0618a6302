"""The service itself: health, readiness, metrics, the models and the dashboard page."""

from __future__ import annotations

import logging
from pathlib import Path

from fastapi import APIRouter, Request
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, Response
from starlette.concurrency import run_in_threadpool

from engine.params import MODELS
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
    for name in MODELS:
        able = [w for w in workers if (w.get("models") or {}).get(name)]
        detail = (
            f"{len(able)} live worker(s)"
            if able
            else ("no live worker" if not workers else "not on any worker")
        )
        out.append(ModelInfo(name=name, available=bool(able), detail=detail))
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
    checks: dict[str, str] = {}
    ok = True
    try:
        state.redis.ping()
        checks["redis"] = "ok"
    except Exception as exc:  # the detail goes to the log, not to whoever asks
        log.warning("readyz: redis: %s", exc)
        ok, checks["redis"] = False, "unavailable"
    try:
        state.storage.check()
        checks["storage"] = "ok"
    except Exception as exc:
        log.warning("readyz: storage: %s", exc)
        ok, checks["storage"] = False, "unavailable"
    try:
        workers = [w for w in state.store.live_workers() if w.get("model_loaded")]
        checks["workers"] = f"{len(workers)} live with a model loaded"
    except Exception:  # Redis is down: already said above
        workers, checks["workers"] = [], "unknown"
    ok = ok and bool(workers)
    body = Health(status="ready" if ok else "not ready", checks=checks)
    return JSONResponse(body.model_dump(), status_code=200 if ok else 503)


@root.get("/metrics", summary="Prometheus metrics", response_class=Response)
async def metrics(request: Request, settings: SettingsDep, store: StoreDep) -> Response:
    if settings.metrics_require_key:
        principal_for(request, presented_key(request))
    return await run_in_threadpool(prom.render, store, rq_queue(request.app.state.redis, settings.queue_name))


@root.get("/", response_class=HTMLResponse, include_in_schema=False)
async def index() -> FileResponse:
    return FileResponse(STATIC_DIR / "index.html", media_type="text/html")
