"""Artifacts: downloads with ETag, Range and presigned redirects."""

from __future__ import annotations

import re

from fastapi import APIRouter, Request
from fastapi.responses import Response, StreamingResponse

from service.api.deps import (
    ArtifactName,
    JobIdPath,
    PrincipalDep,
    SettingsDep,
    StorageDep,
    StoreDep,
    job_or_404,
)
from service.api.problems import (
    ProblemError,
)
from service.domain.schemas import (
    ARTIFACTS,
    artifact_media_type,
)
from service.domain.storage import StorageError, StorageUnavailable

router = APIRouter(prefix="/v1")


@router.get("/jobs/{job_id}/artifacts/{name}", summary="Download an artifact (ETag, Range, or a redirect)")
@router.head(
    "/jobs/{job_id}/artifacts/{name}",
    summary="An artifact's size, ETag and type: the headers of its GET, no body",
    operation_id="head_artifact_v1_jobs__job_id__artifacts__name__head",
)
def get_artifact(
    job_id: JobIdPath,
    name: ArtifactName,
    request: Request,
    settings: SettingsDep,
    store: StoreDep,
    storage: StorageDep,
    who: PrincipalDep,
) -> Response:
    media_type = artifact_media_type(name)
    if media_type is None:
        raise ProblemError(
            404, "artifact_not_found", f"no artifact named {name[:80]!r}; known: {sorted(ARTIFACTS)}"
        )
    rec = job_or_404(store, job_id, who)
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
    if _none_match(request.headers.get("if-none-match"), info.etag):
        return Response(status_code=304, headers={"ETag": etag})
    start, end = 0, info.size - 1
    status = 200
    wanted = request.headers.get("range")
    if wanted and wanted.partition("=")[0].strip().lower() != "bytes":
        wanted = None  # RFC 9110 14.2: a range unit the server does not know is ignored (a 200, whole)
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
    if request.method == "HEAD":  # the headers a GET would send, no body
        return Response(status_code=status, media_type=media_type, headers=headers)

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

    return StreamingResponse(body(), status_code=status, media_type=media_type, headers=headers)


def _none_match(header: str | None, opaque: str) -> bool:
    """Whether ``If-None-Match`` matches the entity tag ``"opaque"``: ``*``, or any tag of its list by
    the weak comparison (RFC 9110 13.1.2: ``W/"x"`` matches ``"x"``)."""
    if not header:
        return False
    if header.strip() == "*":
        return True
    return opaque in re.findall(r'(?:W/)?"([^"]*)"', header)


def _byte_range(header: str, size: int) -> tuple[int, int] | None:
    """(first, last) byte of a single ``bytes=a-b`` / ``a-`` / ``-n`` range, or None if unsatisfiable;
    several ranges are answered with the first (a client may always get less than it asked)."""
    unit, _, spec = header.partition("=")
    if unit.strip().lower() != "bytes" or not spec:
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
