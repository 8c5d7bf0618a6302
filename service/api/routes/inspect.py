"""Inspection: what a mesh file holds (its materials), read as an upload is but with no job made and
nothing kept, so that a form can offer the file's own materials before it submits."""

from __future__ import annotations

import logging
from contextlib import suppress
from pathlib import Path

from fastapi import APIRouter, Request
from starlette.concurrency import run_in_threadpool

from service.api.admission import check_rate, upload_slot
from service.api.deps import PrincipalDep, SettingsDep, StorageDep, StoreDep
from service.api.problems import problem_responses
from service.api.submission import MESH_MEDIA_TYPES, multipart_body, read_form, read_mesh
from service.api.uploads import remove_spool
from service.domain.schemas import MaterialInfo, MeshInspection
from service.domain.storage import StorageError
from service.domain.store import new_job_id

log = logging.getLogger("meshtex")
router = APIRouter(prefix="/v1")


def inspect_body() -> dict:
    file = {
        "type": "string",
        "format": "binary",
        "description": "a mesh, as POST /v1/jobs takes it, within the same limits",
    }
    schema = {"type": "object", "required": ["file"], "properties": {"file": file}}
    return multipart_body(schema, {"file": {"contentType": ", ".join(MESH_MEDIA_TYPES)}})


@router.post(
    "/inspect",
    response_model=MeshInspection,
    summary="What a mesh file holds (its materials), read under the upload limits; no job is made",
    responses=problem_responses(
        (400, "not a multipart body, or a form this operation does not take"),
        (408, "upload_stalled: no byte of the body came for MESHTEX_BODY_IDLE_S seconds"),
        (413, "the upload is over a limit: bytes, faces or placed parts"),
        (415, "the file is not a mesh this service reads"),
        (422, "the file cannot be read as a mesh"),
        (429, "rate limit, uploads in flight or in validation; see Retry-After"),
    ),
    openapi_extra={"requestBody": inspect_body()},
)
async def inspect_mesh(
    request: Request, settings: SettingsDep, store: StoreDep, storage: StorageDep, who: PrincipalDep
) -> MeshInspection:
    await check_rate(store, settings, who.owner)
    with upload_slot(request, settings, who.owner):
        return await _inspect(request, settings, storage, who.owner)


async def _inspect(request: Request, settings, storage, owner: str) -> MeshInspection:
    scratch = new_job_id()
    prefix = f"inspect/{scratch}"
    spools: list[Path] = []
    try:
        form = await read_form(request, storage, settings, prefix, spools)
        choices = await read_mesh(request, settings, form, f"inspect {scratch}", owner)
        upload = form.files[0]
        return MeshInspection(
            input_name=upload.filename,
            size_bytes=upload.size,
            materials=None if choices is None else [MaterialInfo(index=i, name=n) for i, n in choices],
        )
    finally:
        for spool in spools:
            remove_spool(spool)
        with suppress(StorageError):
            await run_in_threadpool(storage.delete_prefix, prefix)
