"""RFC 9457 problem details: every HTTP error is ``application/problem+json`` with a stable ``code``."""

from __future__ import annotations

from fastapi import Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

PROBLEM = "application/problem+json"


def problem_responses(*documented: tuple[int, str]) -> dict:
    """An operation's OpenAPI responses for its refusals, (status, description) each, as the server
    sends them: problem+json (a response ``model`` would document application/json)."""
    schema = {"$ref": "#/components/schemas/Problem"}
    return {
        status: {"description": text, "content": {PROBLEM: {"schema": schema}}} for status, text in documented
    }


class ProblemError(Exception):
    """Raised in routes: becomes a problem+json response."""

    def __init__(
        self,
        status: int,
        code: str,
        detail: str,
        *,
        title: str | None = None,
        headers: dict[str, str] | None = None,
        errors: list[dict] | None = None,
        materials: list[dict] | None = None,
    ) -> None:
        super().__init__(detail)
        self.status, self.code, self.detail = status, code, detail
        self.title = title or code.replace("_", " ")
        self.headers = headers or {}
        self.errors = errors
        self.materials = materials


def problem_response(
    status: int,
    code: str,
    detail: str,
    *,
    title=None,
    headers=None,
    errors=None,
    instance: str | None = None,
    materials: list[dict] | None = None,
) -> JSONResponse:
    body = {
        "type": f"https://meshtex.dev/problems/{code}",
        "title": title or code.replace("_", " "),
        "status": status,
        "detail": detail,
        "code": code,
    }
    if instance:
        body["instance"] = instance
    if errors:
        body["errors"] = errors
    if materials is not None:
        body["materials"] = materials
    return JSONResponse(body, status_code=status, headers=headers, media_type=PROBLEM)


async def problem_handler(request: Request, exc: ProblemError) -> JSONResponse:
    return problem_response(
        exc.status,
        exc.code,
        exc.detail,
        title=exc.title,
        headers=exc.headers,
        errors=exc.errors,
        instance=request.url.path,
        materials=exc.materials,
    )


def _field(loc) -> str:
    parts = [str(p) for p in loc if p not in ("body",)]
    return ".".join(parts) or "body"


async def validation_handler(request: Request, exc: RequestValidationError) -> JSONResponse:
    errors = [
        {"field": _field(e.get("loc", ())), "message": e.get("msg", ""), "type": e.get("type", "")}
        for e in exc.errors()
    ]
    return problem_response(
        422, "invalid_request", "the request is not valid", errors=errors, instance=request.url.path
    )


_HTTP_CODES = {404: "not_found", 405: "method_not_allowed", 401: "unauthorized", 403: "forbidden"}


async def http_handler(request: Request, exc: StarletteHTTPException) -> JSONResponse:
    code = _HTTP_CODES.get(exc.status_code, f"http_{exc.status_code}")
    return problem_response(
        exc.status_code,
        code,
        str(exc.detail),
        headers=getattr(exc, "headers", None),
        instance=request.url.path,
    )


async def unhandled_handler(request: Request, exc: Exception) -> JSONResponse:
    import logging

    logging.getLogger("meshtex").exception("unhandled error on %s", request.url.path)
    return problem_response(
        500, "internal_error", "an internal error occurred; it has been logged", instance=request.url.path
    )


def unavailable_handler(code: str, what: str, retry_after_s: int):
    """A handler for a dependency that is down or restarting: 503 with ``Retry-After``, never a 500;
    the exception's detail goes to the log, not to the client."""

    async def handler(request: Request, exc: Exception) -> JSONResponse:
        import logging

        logging.getLogger("meshtex").error("%s on %s: %s", code, request.url.path, exc)
        return problem_response(
            503,
            code,
            f"{what} is unavailable; try again shortly",
            headers={"Retry-After": str(retry_after_s)},
            instance=request.url.path,
        )

    return handler


storage_handler = unavailable_handler("storage_unavailable", "the object store", 10)
redis_handler = unavailable_handler("redis_unavailable", "the job store", 5)


# Redis answers these while it cannot take writes for a while (out of memory under noeviction, a replica
# during a failover, a failed snapshot, a dataset loading, a cluster resharding): a 503 to retry, as when
# it is down. Any other error reply (a wrong type, a script bug) stays a 500.
REDIS_TRANSIENT = (
    "OOM",
    "READONLY",
    "MISCONF",
    "LOADING",
    "TRYAGAIN",
    "CLUSTERDOWN",
    "MASTERDOWN",
    "NOREPLICAS",
)


def redis_transient(exc: Exception) -> bool:
    """Whether a Redis error reply says "not now" rather than "never"."""
    from redis.exceptions import ClusterDownError, OutOfMemoryError, ReadOnlyError, TryAgainError

    if isinstance(exc, OutOfMemoryError | ReadOnlyError | TryAgainError | ClusterDownError):
        return True
    return str(exc).lstrip().upper().startswith(REDIS_TRANSIENT)


async def redis_refused_handler(request: Request, exc: Exception) -> JSONResponse:
    """Redis error replies: the transient ones (``REDIS_TRANSIENT``) are a 503 with ``Retry-After`` and
    the code of a Redis that is down; the rest are internal errors."""
    if redis_transient(exc):
        return await redis_handler(request, exc)
    return await unhandled_handler(request, exc)


def install_redis_refusals(app) -> None:
    """Register :func:`redis_refused_handler` for Redis error replies (``ResponseError`` and its
    subclasses: ``OutOfMemoryError``, ``ReadOnlyError``, ...) on ``app``."""
    from redis.exceptions import ResponseError

    app.add_exception_handler(ResponseError, redis_refused_handler)
