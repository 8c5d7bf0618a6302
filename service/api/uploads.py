"""Streaming multipart parsing: the file part goes straight to storage while its bytes are counted, so
an upload is never held in memory and stops at the size limit. Storage writes (an S3 multipart upload's
parts) run in the thread pool, off the event loop; a copy spools to a local temporary file for the
API's synchronous validation, which the caller removes on every path (:func:`discard_spools`)."""

from __future__ import annotations

import asyncio
import contextlib
import errno
import functools
import hashlib
import os
import re
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from python_multipart.multipart import MultipartParser, parse_options_header
from starlette.concurrency import run_in_threadpool
from starlette.requests import Request

from service.domain.scratch import scratch_prefix
from service.domain.storage import Storage, StorageUnavailable

MAX_FIELD_BYTES = 1 << 20
MAX_PARTS = 16
HEAD_BYTES = 4096


class UploadTooLarge(Exception):
    """The body passed the configured limit."""


class BadUpload(Exception):
    """The body is not the multipart form we expect."""


class UploadStalled(Exception):
    """The body stopped moving: no byte came for the idle limit."""


FILE_PARTS = ("file", "mask", "reference")
MAX_REFERENCE_PARTS = 6  # a texture job's concept-art images (engine.params.MAX_REFERENCES)
# text parts a client may send as a file part (Swagger UI sends the JSON params as one, named "blob";
# so do Python requests' files=): read as text, within MAX_FIELD_BYTES
TEXT_PARTS = ("params", "kind", "webhook_url", "webhook_events")


@dataclass
class UploadedFile:
    field: str
    filename: str
    key: str
    size: int = 0
    sha256: str = ""
    head: bytes = b""
    spool: Path | None = None  # a local copy for validation; removed by discard_spools


@dataclass
class ParsedUpload:
    """The form's text fields, its one mesh or mask (``files``) and its reference images."""

    fields: dict[str, str] = field(default_factory=dict)
    files: list[UploadedFile] = field(default_factory=list)
    references: list[UploadedFile] = field(default_factory=list)


def safe_filename(name: str | None, default: str = "upload.bin") -> str:
    base = re.split(r"[\\/]", name or "")[-1]
    base = re.sub(r"[^A-Za-z0-9._-]", "_", base).lstrip(".")
    return base[:120] or default


def remove_spool(spool: Path) -> None:
    """Remove a spooled upload and the private folder it lies in."""
    spool.unlink(missing_ok=True)
    with contextlib.suppress(OSError):
        spool.parent.rmdir()


def discard_spools(upload: ParsedUpload | None) -> None:
    for f in [*upload.files, *upload.references] if upload else []:
        if f.spool is not None:
            remove_spool(f.spool)


def part_key(result: ParsedUpload, field: str, name: str, key_prefix: str) -> str:
    """The storage key of a file part: ``key_prefix/name``, a reference beside the mesh under a name of
    its own (at most ``MAX_REFERENCE_PARTS``)."""
    if field != "reference":
        return f"{key_prefix}/{name}"
    taken = [f for f in result.files if f.field == "reference"]
    if len(taken) >= MAX_REFERENCE_PARTS:
        raise BadUpload(f"at most {MAX_REFERENCE_PARTS} reference parts")
    # a second part of one name is stored apart (the submission refuses it, 422); the folder's
    # leading dot keeps it from any file part's name (safe_filename strips dots)
    return f"{key_prefix}/.references/{len(taken)}-{name}"


async def parse_upload(
    request: Request,
    storage: Storage,
    key_prefix: str,
    max_bytes: int,
    *,
    spools: list[Path] | None = None,
    idle_s: float | None = None,
) -> ParsedUpload:
    """Parse ``multipart/form-data`` from the request stream; file parts land under ``key_prefix``.
    ``spools`` collects the local copies made (so the caller removes them even when parsing fails).
    ``idle_s``: the most seconds the body may go without a byte (:class:`UploadStalled`)."""
    boundary = _check_request(request, max_bytes)

    result = ParsedUpload()
    state: dict = {"headers": {}, "field": "", "value": b"", "name": b"", "writer": None, "file": None}
    total = {"bytes": 0}
    ops: list[Callable[[], None]] = []  # storage calls, run after each parsed chunk in the thread pool
    writers: list[list] = []  # [storage writer, its open file, sha256, spool file] of each file part
    spools = spools if spools is not None else []

    def on_part_begin() -> None:
        state["parts"] = state.get("parts", 0) + 1
        if state["parts"] > MAX_PARTS:
            raise BadUpload(f"the form has more than {MAX_PARTS} parts")
        state.update(headers={}, value=b"", writer=None, file=None)

    def on_header_field(data: bytes, start: int, end: int) -> None:
        state["name"] += data[start:end]

    def on_header_value(data: bytes, start: int, end: int) -> None:
        key = state["name"].decode("latin-1").lower()
        state["headers"][key] = state["headers"].get(key, b"") + data[start:end]

    def on_header_end() -> None:
        state["name"] = b""

    def on_headers_finished() -> None:
        _disp, params = parse_options_header(state["headers"].get("content-disposition", b""))
        state["field"] = params.get(b"name", b"").decode("utf-8", "replace")
        # an empty file input comes as filename="" with no bytes (browsers, Swagger UI): a text part
        if params.get(b"filename") and state["field"] not in TEXT_PARTS:
            if state["field"] not in FILE_PARTS:
                raise BadUpload(ONE_FILE)
            name = safe_filename(params[b"filename"].decode("utf-8", "replace"))
            up = UploadedFile(state["field"], name, part_key(result, state["field"], name, key_prefix))
            _open_file_part(up, storage, state, writers, ops, spools)

    def on_part_data(data: bytes, start: int, end: int) -> None:
        chunk = data[start:end]
        total["body"] = total.get("body", 0) + len(chunk)
        if total["body"] > max_bytes + MAX_FIELD_BYTES:
            raise UploadTooLarge(f"the upload is larger than {max_bytes} bytes")
        if state["writer"] is not None:
            up: UploadedFile = state["file"]
            up.size += len(chunk)
            total["bytes"] += len(chunk)
            if total["bytes"] > max_bytes:
                raise UploadTooLarge(f"the upload is larger than {max_bytes} bytes")
            if len(up.head) < HEAD_BYTES:
                up.head += chunk[: HEAD_BYTES - len(up.head)]
            ops.append(lambda w=state["writer"], c=bytes(chunk): _write(w, c))
        else:
            if len(state["value"]) + len(chunk) > MAX_FIELD_BYTES:
                raise BadUpload(f"form field {state['field']!r} is over {MAX_FIELD_BYTES} bytes")
            state["value"] += chunk

    def on_part_end() -> None:
        if state["writer"] is not None:
            result.files.append(state["file"])
            commit = functools.partial(_commit, state["writer"], state["file"])
            state["writer"] = None
            ops.append(commit)
        else:
            result.fields[state["field"]] = state["value"].decode("utf-8", "replace")

    parser = MultipartParser(
        boundary,
        {
            "on_part_begin": on_part_begin,
            "on_part_data": on_part_data,
            "on_part_end": on_part_end,
            "on_header_field": on_header_field,
            "on_header_value": on_header_value,
            "on_header_end": on_header_end,
            "on_headers_finished": on_headers_finished,
        },
    )

    await _feed(request, parser, ops, writers, state, idle_s)
    if state["writer"] is not None:
        await run_in_threadpool(_abort, writers, state)
        raise BadUpload("the multipart body ended inside a file part (truncated upload)")
    result.references = [f for f in result.files if f.field == "reference"]
    result.files = one_file([f for f in result.files if f.field != "reference"])
    return result


ONE_FILE = (
    "send one file: a mesh in the part 'file' (a texture job's concept art beside it, in parts "
    "'reference'), or an images job's mask in 'mask'"
)


def one_file(files: list[UploadedFile]) -> list[UploadedFile]:
    """The form's one file part. Swagger UI sends every file field of the form, an unused one as an
    empty part: empty parts beside a file are dropped (their spools removed); two files, or an empty
    part stored under the file's own key, are a :class:`BadUpload`."""
    if len(files) <= 1:
        return files
    kept = [f for f in files if f.size > 0]
    dropped = [f for f in files if f.size == 0]
    if len(kept) != 1 or any(f.key == kept[0].key for f in dropped):
        raise BadUpload(ONE_FILE)
    for f in dropped:
        if f.spool is not None:
            remove_spool(f.spool)
    return kept


def _check_request(request: Request, max_bytes: int) -> bytes:
    """The form's boundary, once the headers say multipart/form-data with one (400 otherwise) and
    declare no more than the limit allows (413 otherwise); nothing of the body is read here."""
    ctype, options = parse_options_header(request.headers.get("content-type", ""))
    if ctype != b"multipart/form-data" or b"boundary" not in options:
        raise BadUpload("the body must be multipart/form-data with a boundary")
    declared = request.headers.get("content-length")
    if declared and declared.isdigit() and int(declared) > max_bytes + MAX_FIELD_BYTES:
        raise UploadTooLarge(f"the upload declares {declared} bytes; the limit is {max_bytes}")
    return options[b"boundary"]


def _open_file_part(
    up: UploadedFile,
    storage: Storage,
    state: dict,
    writers: list[list],
    ops: list[Callable[[], None]],
    spools: list[Path],
) -> None:
    """Make ``up`` the current part, with its writer ``[storage writer, its open file, sha256, spool
    file]``; opening the storage write and the local spool is queued on ``ops``, for the thread pool."""
    state.update(file=up, writer=[storage.writer(up.key), None, hashlib.sha256(), None])
    writers.append(state["writer"])

    def enter(w=state["writer"], up=up) -> None:  # in the thread pool, as every file operation
        suffix = Path(up.filename).suffix[:16]
        # a folder of its own: nothing else lies beside the file a reader opens
        folder = Path(tempfile.mkdtemp(prefix=scratch_prefix("upload")))
        spool = folder / f"upload{suffix}"
        fd = os.open(spool, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        up.spool = spool
        spools.append(up.spool)
        w[3] = os.fdopen(fd, "wb")
        w[1] = w[0].__enter__()

    ops.append(enter)


async def _feed(
    request: Request,
    parser: MultipartParser,
    ops: list[Callable[[], None]],
    writers: list[list],
    state: dict,
    idle_s: float | None = None,
) -> None:
    """Stream the body through ``parser``, running the storage calls it queues on ``ops`` in the thread
    pool after each chunk; on a failure every open write is aborted, and the parser's own errors (a
    full disk aside: :class:`StorageUnavailable`) become :class:`BadUpload`."""
    try:
        chunks = request.stream().__aiter__()
        while True:
            try:
                chunk = await asyncio.wait_for(chunks.__anext__(), idle_s)
            except StopAsyncIteration:
                break
            except TimeoutError:
                raise UploadStalled(f"no byte of the body came for {idle_s:g} s") from None
            parser.write(chunk)
            if ops:
                await run_in_threadpool(_run_ops, ops)
        parser.finalize()
        if ops:
            await run_in_threadpool(_run_ops, ops)
    except (UploadTooLarge, BadUpload, UploadStalled):
        await run_in_threadpool(_abort, writers, state)
        raise
    except Exception as exc:  # the multipart parser's own errors; storage failures pass through
        await run_in_threadpool(_abort, writers, state)
        if type(exc).__module__.startswith("service.domain.storage"):
            raise
        if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT):
            # a full disk (the spool's or the file store's) is the server's trouble, not the upload's
            raise StorageUnavailable(f"no space left to store the upload ({exc.strerror})") from exc
        raise BadUpload(f"the multipart body cannot be parsed: {exc}") from exc


def _run_ops(ops: list[Callable[[], None]]) -> None:
    """Run the queued storage calls, in order, each removed before it runs."""
    while ops:
        ops.pop(0)()


def _commit(writer: list, up: UploadedFile) -> None:
    """The end of a file part: close its spool, record its hash, complete its storage write."""
    writer[3].close()
    up.sha256 = writer[2].hexdigest()
    writer[0].__exit__(None, None, None)
    writer[1] = None


def _write(writer: list, chunk: bytes) -> None:
    """One chunk of a file part: to storage, to the local spool, into the hash."""
    writer[1].write(chunk)
    writer[3].write(chunk)
    writer[2].update(chunk)


def _abort(writers: list[list], state: dict) -> None:
    """Abort every storage write still open (nothing appears under its key)."""
    for w in writers:
        if w[1] is not None:
            with contextlib.suppress(Exception):
                w[0].__exit__(BadUpload, BadUpload("aborted"), None)
            w[1] = None
        if w[3] is not None:
            with contextlib.suppress(Exception):
                w[3].close()
    state["writer"] = None
