"""The add-on's HTTP client for a meshtex server, over ``urllib`` (Blender's Python has no requests):
the multipart upload with an ``Idempotency-Key``, the API key as a bearer token, a job's record, its
cancel, an artifact's download. An error answer (``application/problem+json``) is a :class:`ServerError`
with the server's code and message. No bpy here: it runs in the job's thread."""

from __future__ import annotations

import json
import time
import urllib.error
import urllib.parse
import urllib.request
import uuid

TERMINAL = ("succeeded", "failed", "canceled")
SUBMIT_ATTEMPTS = 5  # a lost answer, a 5xx or a 429 is tried again with the same key


class ServerError(Exception):
    """What the server (or the way to it) answered instead: ``status`` (0: unreachable), ``code``."""

    def __init__(self, status: int, code: str, message: str, retry_after: float | None = None) -> None:
        super().__init__(f"[{code}] {message}")
        self.status, self.code, self.message, self.retry_after = status, code, message, retry_after


class _SameOriginRedirects(urllib.request.HTTPRedirectHandler):
    """Follow a redirect (a presigned artifact URL) without taking the API key to another origin."""

    def redirect_request(self, req, fp, code, msg, headers, newurl):
        new = super().redirect_request(req, fp, code, msg, headers, newurl)
        if new is not None and urllib.parse.urlsplit(newurl)[:2] != urllib.parse.urlsplit(req.full_url)[:2]:
            new.remove_header("Authorization")
        return new


def _problem(status: int, body: bytes, headers) -> ServerError:
    try:
        doc = json.loads(body.decode("utf-8"))
    except ValueError:
        doc = {}
    if not isinstance(doc, dict):
        doc = {}
    message = doc.get("detail") or doc.get("title") or body.decode("utf-8", "replace")[:300]
    for e in doc.get("errors") or []:
        if isinstance(e, dict) and e.get("message"):
            message += f"; {e.get('field', '?')}: {e['message']}"
    try:
        retry = float(headers.get("Retry-After", "")) if headers is not None else None
    except ValueError:
        retry = None
    return ServerError(status, doc.get("code") or f"http_{status}", message, retry)


def multipart(fields: dict[str, str], files: list[tuple[str, str, bytes, str]]) -> tuple[bytes, str]:
    """(body, content type) of a ``multipart/form-data`` form: text ``fields``, then ``files`` as
    (part name, file name, bytes, media type)."""
    boundary = f"meshtex-{uuid.uuid4().hex}"
    out = bytearray()
    for name, value in fields.items():
        out += f'--{boundary}\r\nContent-Disposition: form-data; name="{name}"\r\n\r\n'.encode()
        out += value.encode("utf-8") + b"\r\n"
    for name, filename, data, media in files:
        safe = filename.replace('"', "_").replace("\r", "_").replace("\n", "_")
        out += (
            f'--{boundary}\r\nContent-Disposition: form-data; name="{name}"; filename="{safe}"\r\n'
            f"Content-Type: {media}\r\n\r\n"
        ).encode()
        out += data + b"\r\n"
    out += f"--{boundary}--\r\n".encode()
    return bytes(out), f"multipart/form-data; boundary={boundary}"


class Client:
    """A meshtex server at ``base_url`` (``http://host:8000``), with ``api_key`` where it needs one."""

    def __init__(self, base_url: str, api_key: str = "", timeout: float = 60.0) -> None:
        self.base = base_url.rstrip("/")
        self.api_key, self.timeout = api_key, timeout
        self.opener = urllib.request.build_opener(_SameOriginRedirects)

    def request(
        self, method: str, path: str, body: bytes | None = None, headers: dict | None = None
    ) -> bytes:
        """The answer's body; :class:`ServerError` for an error answer or no answer."""
        url = path if path.startswith("http") else self.base + path
        req = urllib.request.Request(url, data=body, method=method, headers=dict(headers or {}))
        if self.api_key:
            req.add_header("Authorization", f"Bearer {self.api_key}")
        try:
            with self.opener.open(req, timeout=self.timeout) as resp:
                return resp.read()
        except urllib.error.HTTPError as exc:
            raise _problem(exc.code, exc.read(), exc.headers) from None
        except (urllib.error.URLError, OSError) as exc:
            reason = getattr(exc, "reason", exc)
            raise ServerError(0, "unreachable", f"{self.base} cannot be reached: {reason}") from None

    def json(self, method: str, path: str, body: bytes | None = None, headers: dict | None = None) -> dict:
        return json.loads(self.request(method, path, body, headers).decode("utf-8"))

    def submit(self, glb: bytes, filename: str, params: dict, sleep=time.sleep) -> dict:
        """POST the mesh and ``params`` as a texture job: its record. One ``Idempotency-Key`` for every
        try, so a retried POST never makes a second job; a 429 or 5xx waits as the server asks."""
        body, media = multipart(
            {"params": json.dumps(params)}, [("file", filename, glb, "model/gltf-binary")]
        )
        headers = {"Content-Type": media, "Idempotency-Key": str(uuid.uuid4())}
        for attempt in range(SUBMIT_ATTEMPTS):
            try:
                return self.json("POST", "/v1/jobs", body, headers)
            except ServerError as exc:
                again = exc.status == 0 or exc.status == 429 or exc.status >= 500
                if not again or attempt == SUBMIT_ATTEMPTS - 1:
                    raise
                sleep(min(30.0, exc.retry_after or 2.0**attempt))
        raise AssertionError("unreachable")

    def job(self, job_id: str) -> dict:
        return self.json("GET", f"/v1/jobs/{urllib.parse.quote(job_id)}")

    def cancel(self, job_id: str) -> dict:
        return self.json("POST", f"/v1/jobs/{urllib.parse.quote(job_id)}/cancel")

    def download(self, url: str) -> bytes:
        return self.request("GET", url)
