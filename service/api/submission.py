"""The HTTP face's reading of a job submission: the multipart form's schema, its params, webhook,
mesh or mask checked (the mesh in a limited child, :mod:`service.api.validation`), and the domain's
refusals as problems. The route is ``service.api.routes.jobs.create_job``."""

from __future__ import annotations

import logging
from collections.abc import Iterator
from contextlib import contextmanager

from fastapi import Request
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool

from engine.costs import check_memory_fits
from engine.errors import MaterialSelectionError, OverMemoryBudget
from engine.params import plain_message
from engine.registry import default_quality
from service.api.admission import quota_exceeded, too_many_active
from service.api.problems import (
    ProblemError,
)
from service.api.uploads import BadUpload, ParsedUpload, UploadStalled, UploadTooLarge, parse_upload
from service.api.validation import MeshParser
from service.domain.schemas import (
    EVENTS,
    ImagesJobParams,
    TextureJobParams,
)
from service.domain.settings import Settings
from service.domain.store import JobStore
from service.domain.submit import (
    Accepted,
    IdempotencyKeyReused,
    IdempotentJobGone,
    QueueUnavailable,
    QuotaExceeded,
    StoredInput,
    Submission,
    TooManyActiveJobs,
    engine_params,
    memory_room,
    submit,
)
from service.domain.webhooks import WebhookURLError, check_webhook_url

log = logging.getLogger("meshtex")


MAX_WEBHOOK_URL = 2048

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


def multipart_body(schema: dict, encoding: dict) -> dict:
    """An OpenAPI request body of ``multipart/form-data`` with ``schema`` and its parts' ``encoding``."""
    return {"required": True, "content": {"multipart/form-data": {"schema": schema, "encoding": encoding}}}


def create_job_body() -> dict:
    """The multipart body of POST /v1/jobs: ``params`` is a JSON part whose schema depends on ``kind``."""
    events = "|".join(EVENTS)
    return multipart_body(
        {
            "type": "object",
            # open on purpose: the server ignores text parts it does not name (as form posts
            # that carry a client's own fields expect); only a second file part is refused
            "description": "Other text parts are ignored; one file part only, `file` or `mask` "
            "(400 bad_upload otherwise), and for a texture job up to 6 `reference` parts, each the "
            "image of one entry of `params.references` by its file name. `params` may come as a text "
            "part or as a file part of JSON (as Swagger UI and requests' files= send it).",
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
                "reference": {
                    "type": "array",
                    "maxItems": 6,
                    "items": {"type": "string", "format": "binary"},
                    "description": "texture: concept art, a PNG, JPEG or WebP of at most 4096 px a "
                    "side each, with or without alpha, on a plain or transparent background; its file "
                    "name is the `image` of its entry in `params.references` (422 reference_missing "
                    "for an entry without one, reference_empty for an image without a subject)",
                },
                "webhook_url": {
                    "type": "string",
                    "default": "",  # none (a form's empty field): Swagger UI sends nothing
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
                        "reference": False,
                    },
                    "required": ["kind"],
                },
            ],
        },
        {
            "params": {"contentType": "application/json"},
            "file": {"contentType": ", ".join(MESH_MEDIA_TYPES)},
            "mask": {"contentType": ", ".join(MASK_MEDIA_TYPES)},
        },
    )


async def read_form(request: Request, storage, settings: Settings, prefix: str, spools: list) -> ParsedUpload:
    """The multipart form, its files streamed under ``prefix`` (their local copies in ``spools``), or
    the problem: 408 ``upload_stalled``, 413 ``file_too_large``, 400 ``bad_upload``."""
    try:
        return await parse_upload(
            request, storage, prefix, settings.max_upload_bytes, spools=spools, idle_s=settings.body_idle_s
        )
    except UploadStalled as exc:
        raise ProblemError(408, "upload_stalled", str(exc)) from None
    except UploadTooLarge as exc:
        raise ProblemError(413, "file_too_large", str(exc)) from None
    except BadUpload as exc:
        raise ProblemError(400, "bad_upload", str(exc)) from None


def submit_job(
    store: JobStore,
    settings: Settings,
    owner: str,
    job_id: str,
    submission: Submission,
    idempotency_key: str | None,
) -> Accepted:
    """The domain's :func:`submit`, its refusals as problems."""
    try:
        return submit(
            store,
            queue_name=settings.queue_name,
            prep_queue_name=settings.prep_queue_name,
            owner=owner,
            job_id=job_id,
            submission=submission,
            max_active=settings.max_active_jobs_per_key,
            idempotency_key=idempotency_key,
            quota=(settings.max_records_per_key, settings.max_stored_bytes_per_key),
        )
    except TooManyActiveJobs:
        raise too_many_active(settings) from None
    except QuotaExceeded as exc:
        raise quota_exceeded(str(exc)) from None
    except IdempotencyKeyReused as exc:
        raise ProblemError(422, exc.code, exc.message) from None
    except IdempotentJobGone as exc:
        raise ProblemError(409, exc.code, exc.message) from None
    except QueueUnavailable as exc:
        raise ProblemError(503, exc.code, exc.message, headers={"Retry-After": "5"}) from None


async def read_submission(
    request: Request, settings: Settings, form: ParsedUpload, job_id: str, owner: str
) -> Submission:
    """The job the form asks for, checked: its params, webhook, and the file or mask it carries."""
    kind = form.fields.get("kind", "texture")
    if kind not in ("texture", "images"):
        raise ProblemError(
            422,
            "invalid_request",
            f"kind must be 'texture' or 'images', got {kind[:40]!r}",
            errors=[{"field": "kind", "message": "texture or images"}],
        )
    model = _read_params(form, kind, settings)
    await run_in_threadpool(check_model_served, request.app.state.store, settings, model.model)
    webhook_url, events = await _read_webhook(form, settings, owner)

    upload = form.files[0] if form.files else None
    if kind == "texture":
        choices = await read_mesh(request, settings, form, job_id, owner)
        if model.materials is not None and choices is not None:
            _check_materials(model.materials, choices)
        await run_in_threadpool(check_memory, request.app.state.store, settings, model, choices)
    elif upload is not None:
        if upload.field != "mask":
            raise ProblemError(
                422,
                "invalid_request",
                "an images job takes no mesh; its optional mask goes in a part named 'mask'",
                errors=[{"field": upload.field, "message": "not for images jobs"}],
            )
        with _validation_slot(request, settings, owner):
            await _validate_mask(upload.spool, settings, request.app.state.mask_parser, job_id)
    references = await read_references(request, settings, form, model, job_id, owner)

    return Submission(
        kind=kind,
        params=model,
        input=StoredInput(upload.filename, upload.key, upload.sha256, upload.size) if upload else None,
        webhook_url=webhook_url,
        webhook_events=tuple(events),
        references=references,
    )


async def read_references(
    request: Request, settings: Settings, form: ParsedUpload, params, job_id: str, owner: str
) -> dict[str, StoredInput]:
    """The form's ``reference`` parts, each the image of one entry of ``params.references`` (matched
    by file name) and read in a validation child (readable under the pixel cap, with a subject): 422
    ``reference_missing`` for an entry without its part, a part no entry names, or a job kind that
    takes none; the image's own code (413 ``image_too_large``, 422 ``reference_unreadable`` or
    ``reference_empty``)."""
    from service.api.uploads import safe_filename

    wanted = {safe_filename(ref.image): ref.image for ref in getattr(params, "references", None) or ()}
    names = [f.filename for f in form.references]
    if len(set(names)) != len(names):
        twice = sorted({n for n in names if names.count(n) > 1})
        raise ProblemError(
            422,
            "reference_duplicate",
            f"two reference parts are named {twice[0]!r}: each image needs a file name of its own",
            errors=[{"field": "reference", "message": "file names repeat"}],
        )
    sent = {f.filename: f for f in form.references}
    missing = sorted(name for part, name in wanted.items() if part not in sent)
    if missing:
        raise ProblemError(
            422,
            "reference_missing",
            f"params.references names {', '.join(map(repr, missing))}, but no part 'reference' carries "
            "that file",
            errors=[{"field": "params.references", "message": "image not sent"}],
        )
    extra = sorted(set(sent) - set(wanted))
    if extra:
        raise ProblemError(
            422,
            "reference_unnamed",
            f"the reference part {extra[0]!r} is the image of no entry of params.references",
            errors=[{"field": "reference", "message": "not named by params.references"}],
        )
    for part in sent.values():
        with _validation_slot(request, settings, owner):
            await _validate_reference(part, settings, request.app.state.reference_parser, job_id)
    return {wanted[name]: StoredInput(f.filename, f.key, f.sha256, f.size) for name, f in sent.items()}


async def _validate_reference(part, settings: Settings, parser: MeshParser, job_id: str) -> None:
    outcome = await run_in_threadpool(parser.parse, part.spool, settings.mesh_limits(textures=True))
    if outcome.status == "ok":
        return
    if outcome.status == "unavailable":
        raise reader_unavailable()
    field = [{"field": "reference", "message": part.filename}]
    if outcome.status == "refused":
        status = 413 if outcome.code == "image_too_large" else 422
        raise ProblemError(status, outcome.code, outcome.message, errors=field)
    if outcome.status == "crashed":
        log.warning("job %s: a reference could not be read: %s", job_id, outcome.message)
    if outcome.status in ("memory", "timeout"):
        detail = f"reading {part.filename!r} costs more than the server allows"
        raise ProblemError(413, "image_too_large", detail, errors=field)
    detail = f"{part.filename!r} cannot be read as an image"
    raise ProblemError(422, "reference_unreadable", detail, errors=field)


async def read_mesh(
    request: Request, settings: Settings, form: ParsedUpload, job_id: str, owner: str
) -> list[tuple[int, str]] | None:
    """The form's mesh part, checked (present, not empty, a format this service reads) and read in a
    validation child under the limits; its materials, (index, name) (None: not known here)."""
    from engine.io.mesh import sniff_format

    upload = form.files[0] if form.files else None
    if upload is None or upload.field != "file":
        raise ProblemError(
            422,
            "invalid_request",
            "a mesh file part named 'file' is required",
            errors=[{"field": "file", "message": "required"}],
        )
    if upload.size == 0 or (upload.size <= len(upload.head) and not upload.head.strip()):
        raise ProblemError(  # the same answer as any other file without faces
            422,
            "no_faces",
            "the uploaded file is empty: it has no faces",
            errors=[{"field": "file", "message": "empty"}],
        )
    if sniff_format(upload.head, upload.size) is None:
        raise ProblemError(
            415,
            "unsupported_media_type",
            "the file is not a mesh this service reads (OBJ, zip bundle, GLB/glTF, PLY, STL, OFF)",
            errors=[{"field": "file", "message": "unknown format"}],
        )
    with _validation_slot(request, settings, owner):
        return await _validate_mesh(upload.spool, settings, request.app.state.parser, job_id)


def check_model_served(store, settings: Settings, model: str) -> None:
    """422 ``model_unavailable`` when model workers are live and none of them runs ``model`` (the job
    would fail there with ``model_not_found``); with no live model worker at all, or with
    ``MESHTEX_ACCEPT_UNSERVED_MODELS``, the job waits in the queue for one."""
    if model == "auto" or settings.accept_unserved_models:
        return
    workers = [w for w in store.live_workers() if w.get("role") != "prep"]
    if workers and not any((w.get("models") or {}).get(model) for w in workers):
        raise ProblemError(
            422,
            "model_unavailable",
            f"no live worker runs the model {model!r} (GET /v1/models lists what the workers run); "
            "a server with MESHTEX_ACCEPT_UNSERVED_MODELS=true queues such jobs for workers yet to come",
            errors=[{"field": "params.model", "message": "not on any worker"}],
        )


def check_memory(store, settings: Settings, params: TextureJobParams, choices: list | None) -> None:
    """422 ``over_memory_budget`` when what the job needs whatever its chunks (its latent texture, its
    bake's solve and its textures: :func:`engine.costs.memory_floor`) fits no live worker's memory
    budget (:func:`service.domain.submit.memory_room`). Nothing is queued that would fail there."""
    model, engine = engine_params(params, default_quality(params.model, settings.default_quality))
    room = memory_room(store, settings.memory_budget, model)
    if room is None:
        return
    try:
        check_memory_fits(engine, len(choices) if choices else 1, room)
    except OverMemoryBudget as exc:
        raise ProblemError(
            422,
            "over_memory_budget",
            exc.message,
            errors=[{"field": "params", "message": "needs more memory than a worker's budget"}],
        ) from None


def _read_params(form: ParsedUpload, kind: str, settings: Settings) -> TextureJobParams | ImagesJobParams:
    """The params part, parsed as the model of ``kind``: 422 when it is missing or not valid, or when
    a texture job asks for more looks than the server takes."""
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
                "message": plain_message(e["msg"]),
                "type": e["type"],
            }
            for e in exc.errors()
        ]
        code = "invalid_params"
        if any(e["type"] == "duplicate_variant_names" for e in errors):
            code = "duplicate_variant_names"  # a rule the schema cannot state: a code of its own
        raise ProblemError(422, code, "the params are not valid", errors=errors) from None
    if kind == "texture" and len(model.look_specs()) > settings.max_variants:
        looks = len(model.look_specs())
        raise ProblemError(
            422,
            "too_many_variants",
            f"the job has {looks} looks (its prompt and variants); this server takes at most "
            f"{settings.max_variants} in one job (MESHTEX_MAX_VARIANTS)",
            errors=[{"field": "params.variants", "message": f"at most {settings.max_variants} looks"}],
        )
    return model


async def _read_webhook(form: ParsedUpload, settings: Settings, owner: str) -> tuple[str | None, list[str]]:
    """The webhook URL (None: none) and its events, checked: 422 when the URL is too long, an event is
    unknown, the URL's host is not allowed, or the server has no secret to sign the deliveries with."""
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
        if settings.secret_for(owner) is None:  # deliveries are never sent unsigned
            raise ProblemError(
                422,
                "webhook_unsigned",
                "this server has no webhook signing secret for your key, and it sends no unsigned "
                "deliveries: its operator sets MESHTEX_WEBHOOK_SECRET (or MESHTEX_WEBHOOK_SECRETS per key; "
                "`meshtex webhook-secret` prints a new one)",
                errors=[{"field": "webhook_url", "message": "no signing secret on the server"}],
            )
    return webhook_url, events


@contextmanager
def _validation_slot(request: Request, settings: Settings, owner: str) -> Iterator[None]:
    """One of the API's validation slots for ``owner`` while an upload is read, or a refusal: 429 when
    the key has its share running, 503 when the process has all of its own running."""
    slots = request.app.state.validations
    release = slots.acquire(owner)
    if release is None:
        if slots.full():
            raise ProblemError(
                503,
                "validation_busy",
                f"the server is reading {settings.max_validations} uploads already (MESHTEX_MAX_VALIDATIONS)",
                headers={"Retry-After": "5"},
            )
        raise ProblemError(
            429,
            "too_many_validations",
            f"at most {settings.max_validations_per_key} uploads of a key are read at once "
            "(MESHTEX_MAX_VALIDATIONS_PER_KEY)",
            headers={"Retry-After": "5"},
        )
    try:
        yield
    finally:
        release()


def reader_unavailable() -> ProblemError:
    return ProblemError(
        503,
        "validation_busy",
        "the server cannot start the reader of uploads now; try again",
        headers={"Retry-After": "5"},
    )


async def _validate_mask(path, settings: Settings, parser: MeshParser, job_id: str) -> None:
    """An images job's optional file part is its mask: a PNG or JPEG (white = the shared region),
    read in full in a validation child under its limits and the pixel cap
    (:func:`engine.io.mask.check_mask`); a truncated, oversized or costly image is refused before the
    job is queued."""
    outcome = await run_in_threadpool(parser.parse, path, settings.mesh_limits(textures=True))
    if outcome.status == "ok":
        return
    if outcome.status == "unavailable":
        raise reader_unavailable()
    if outcome.status == "refused":
        status = 413 if outcome.code == "image_too_large" else 415
        short = "too many pixels" if status == 413 else "not a PNG or JPEG"
        raise ProblemError(
            status, outcome.code, outcome.message, errors=[{"field": "file", "message": short}]
        )
    if outcome.status == "crashed":
        log.warning("job %s: the mask could not be read: %s", job_id, outcome.message)
    detail = {
        "memory": f"reading the mask needs more than {settings.validation_memory} of memory",
        "timeout": "reading the mask takes longer than the server allows "
        f"({settings.validation_timeout_s:g} s)",
    }.get(outcome.status, "the mask cannot be read")
    status = 413 if outcome.status in ("memory", "timeout") else 415
    code = "image_too_large" if status == 413 else "unsupported_media_type"
    raise ProblemError(status, code, detail, errors=[{"field": "file", "message": "cannot be read"}])


def _check_materials(selection, choices: list[tuple[int, str]]) -> None:
    """422 ``unknown_material`` (listing the file's materials) or ``empty_selection``."""
    from engine.io.mesh import select_materials

    try:
        picked = select_materials(choices, selection)
    except MaterialSelectionError as exc:
        raise ProblemError(
            422,
            exc.code,
            exc.message,
            errors=[{"field": "params.materials", "message": "not in the file"}],
            materials=[{"index": i, "name": n} for i, n in choices],
        ) from None
    if not picked:
        raise ProblemError(
            422,
            "empty_selection",
            "materials selects no material of the file",
            errors=[{"field": "params.materials", "message": "selects nothing"}],
            materials=[{"index": i, "name": n} for i, n in choices],
        )


async def _validate_mesh(
    path, settings: Settings, parser: MeshParser, job_id: str
) -> list[tuple[int, str]] | None:
    """Load the geometry (no texture is decoded here) under the limits, in a child process with its own
    memory and time limits (:mod:`service.api.validation`); every failure is a 4xx. Returns the mesh's
    materials, (index, name), for a ``materials`` selection (None: not known here)."""
    limits = settings.mesh_limits(textures=False)
    outcome = await run_in_threadpool(parser.parse, path, limits)
    if outcome.status == "ok":
        return outcome.material_choices()
    if outcome.status == "unavailable":
        raise reader_unavailable()
    ended = {  # a read that ended other than in the reader's own refusal: (status, code, detail, short)
        "memory": (
            413,
            "file_too_large",
            f"reading the mesh needs more than {settings.validation_memory} of memory (the server's "
            "MESHTEX_VALIDATION_MEMORY); simplify the asset or ask for a higher limit",
            "too large",
        ),
        "timeout": (
            422,
            "parse_timeout",
            f"reading the mesh takes longer than the server allows ({settings.validation_timeout_s:g} s, "
            "MESHTEX_VALIDATION_TIMEOUT_S)",
            "too slow to read",
        ),
        "crashed": (422, "parse_error", "the mesh file cannot be read", "unreadable"),
    }
    if outcome.status in ended:
        if outcome.status == "crashed":  # logged with the job, not shown
            log.warning("job %s: the upload could not be read: %s", job_id, outcome.message)
        status, code, detail, short = ended[outcome.status]
        raise ProblemError(status, code, detail, errors=[{"field": "file", "message": short}])
    too_big = (
        "too_many_faces",
        "too_many_parts",
        "too_many_materials",
        "file_too_large",
        "bundle_too_large",
        "image_too_large",
    )
    status = 413 if outcome.code in too_big else 422
    raise_with = {  # the setting that sets each limit, for whoever runs the server
        "too_many_faces": "MESHTEX_MAX_FACES",
        "too_many_parts": "MESHTEX_MAX_PLACEMENTS",
        "too_many_materials": "MESHTEX_MAX_MATERIALS",
        "image_too_large": "MESHTEX_MAX_IMAGE_PIXELS",
    }
    detail = outcome.message
    if outcome.code in raise_with and raise_with[outcome.code] not in detail:
        detail += f" (the server's {raise_with[outcome.code]}; simplify the asset or ask for a higher limit)"
    raise ProblemError(status, outcome.code, detail, errors=[{"field": "file", "message": outcome.message}])
