"""What the routes are given: the settings, the store, the storage, the caller, and checked path values."""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, Request
from fastapi import Path as PathParam
from fastapi.security import APIKeyHeader, HTTPBearer

from service.api.problems import (
    ProblemError,
)
from service.domain.jobview import job_public
from service.domain.queue import (
    queue_of,
    queue_position,
)
from service.domain.schemas import (
    ARTIFACT_NAME,
    ARTIFACTS,
    JobPublic,
)
from service.domain.settings import Settings, hash_key
from service.domain.storage import Storage
from service.domain.store import JobStore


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


def presented_key(request: Request) -> str | None:
    """The API key a request carries: ``X-API-Key``, else ``Authorization: Bearer KEY``."""
    key = request.headers.get("x-api-key")
    if key:
        return key
    scheme, _, credentials = (request.headers.get("authorization") or "").partition(" ")
    return credentials.strip() or None if scheme.lower() == "bearer" else None


async def get_principal(request: Request) -> Principal:
    """The caller. One dependency that reads both headers itself: the two schemes are declared in the
    spec (:func:`security_schemes`) rather than solved per request, on the hottest path there is."""
    return principal_for(request, presented_key(request))


def security_schemes() -> tuple[dict, list[dict]]:
    """The spec's securitySchemes and the requirement of the operations that take a caller."""
    from fastapi.encoders import jsonable_encoder

    schemes = {
        s.scheme_name: jsonable_encoder(s.model, by_alias=True, exclude_none=True)
        for s in (bearer_scheme, api_key_scheme)
    }
    return schemes, [{name: []} for name in schemes]


SettingsDep = Annotated[Settings, Depends(get_settings)]
StoreDep = Annotated[JobStore, Depends(get_store)]
StorageDep = Annotated[Storage, Depends(get_storage)]
PrincipalDep = Annotated[Principal, Depends(get_principal)]


def _position(request: Request | None, rec: dict) -> int | None:
    if request is None or rec["status"] != "queued" or not rec.get("rq_id"):
        return None
    queue = queue_of(rec, request.app.state.settings.queue_name)
    return queue_position(request.app.state.redis, queue, rec["rq_id"])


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
    str,
    PathParam(
        description="an artifact's name: " + ", ".join(sorted(ARTIFACTS)) + ", or texture_<variant>.png",
        json_schema_extra={"pattern": ARTIFACT_NAME},
    ),
]


def check_job_id(job_id: str) -> None:
    if not UUID_RE.fullmatch(job_id):  # the canonical 8-4-4-4-12 form, as the spec says
        raise ProblemError(422, "invalid_job_id", f"job id must be a UUID, got {job_id[:64]!r}")


def visible(rec: dict | None, job_id: str, who: Principal) -> dict:
    if rec is None or (not who.admin and rec.get("owner") != who.owner):
        raise ProblemError(404, "job_not_found", f"no job {job_id}")
    return rec


def job_or_404(store: JobStore, job_id: str, who: Principal) -> dict:
    check_job_id(job_id)
    return visible(store.get(job_id), job_id, who)
