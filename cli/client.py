"""``meshtex submit``: post a mesh and a prompt, follow the event stream with a progress bar, download."""

from __future__ import annotations

import contextlib
import json
import os
import sys
import time
import uuid
from pathlib import Path

TERMINAL = ("succeeded", "failed", "canceled")
POST_ATTEMPTS = 6  # about 30 s of backoff (longer when the server asks, with Retry-After)
DOWNLOAD_ATTEMPTS = 6


class Unavailable(Exception):
    """The server answered 5xx or 429: worth another try, after ``retry_after`` seconds if it said."""

    def __init__(self, resp) -> None:
        super().__init__(f"HTTP {resp.status_code}")
        try:
            self.retry_after = float(resp.headers.get("retry-after", ""))
        except ValueError:
            self.retry_after = None


def _check(resp):
    if resp.status_code == 429 or resp.status_code >= 500:
        raise Unavailable(resp)
    return resp


def _wait(state) -> float:
    """Exponential backoff, 0.5 s doubling to 30 s; at least what the server asked for (up to 60 s)."""
    from tenacity import wait_exponential

    base = wait_exponential(multiplier=0.5, min=0.5, max=30)(state)
    asked = getattr(state.outcome.exception(), "retry_after", None)
    return max(base, min(asked, 60.0)) if asked else base


def _say(state) -> None:
    exc = state.outcome.exception()
    print(f"server unavailable ({exc}); retrying in {state.next_action.sleep:.1f} s", file=sys.stderr)


def retrying(*, attempts: int | None = None, sleep=None):
    """A tenacity policy: retry transport errors and 5xx/429 answers with backoff; others go through."""
    import httpx
    from tenacity import Retrying, retry_if_exception_type, stop_after_attempt, stop_never

    return Retrying(
        retry=retry_if_exception_type((httpx.TransportError, Unavailable)),
        wait=_wait,
        stop=stop_never if attempts is None else stop_after_attempt(attempts),
        sleep=sleep or time.sleep,
        before_sleep=_say,
        reraise=True,
    )


def _headers(args) -> dict[str, str]:
    key = args.api_key or os.environ.get("MESHTEX_API_KEY")
    return {"Authorization": f"Bearer {key}"} if key else {}


def job_params(args) -> dict:
    """The job's parameters: the options given (derived from TextureJobParams) over ``--params`` JSON."""
    from cli.params import param_values
    from service.domain.schemas import TextureJobParams

    return {**json.loads(args.params), **param_values(args, TextureJobParams)}


def reference_files(params: dict) -> list[Path]:
    """The local images ``--reference [LOOK:]VIEW=PATH`` names, in order; ``params`` then names each by
    its file name alone, the name of the part that carries it (no local path goes to the server)."""
    from engine.params import Reference

    files, named = [], []
    for item in params.get("references") or []:
        ref = Reference.model_validate(item)
        files.append(Path(ref.image))
        named.append({**ref.model_dump(exclude_none=True), "image": Path(ref.image).name})
    if named:
        params["references"] = named
    return files


def connect(args, transport=None):
    """An httpx client on ``--server`` with the API key, for every job command."""
    import httpx

    return httpx.Client(
        base_url=args.server.rstrip("/"),
        headers=_headers(args),
        timeout=httpx.Timeout(60.0, read=None),
        transport=transport,
    )


MARKER = ".meshtex-job"  # in an --out folder: the id of the job whose files it holds


class OutInUse(Exception):
    """``--out`` holds files that are not this job's."""


def claim_out(out: Path, job_id: str | None) -> None:
    """Make ``out`` the folder of job ``job_id`` (None: a job yet to be submitted). Refuses a folder
    that holds anything but this job's own files: two jobs' artifacts are never mixed."""
    if out.exists() and not out.is_dir():
        raise OutInUse(f"{out} is a file, not a folder")
    if out.is_dir() and any(out.iterdir()):
        marker = out / MARKER
        owner = marker.read_text().strip() if marker.is_file() else None
        if owner is None or owner != job_id:
            whose = f"job {owner}'s files" if owner else "other files"
            raise OutInUse(f"{out} already holds {whose}: choose another --out (or empty it)")
    if job_id is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / MARKER).write_text(job_id + "\n")


def out_of(args, job_id: str) -> Path:
    """The job's download folder: ``--out``, or ``out/<job id>``."""
    return Path(args.out) if args.out is not None else Path("out") / job_id


def fetch_artifacts(client, job: dict, out: Path, *, sleep=None) -> list[str]:
    """Download a succeeded job's artifacts into ``out`` (claimed for it first); their names."""
    claim_out(out, job["id"])
    wanted = safe_artifacts(job["artifacts"], out)
    for name, url in wanted.items():
        retrying(attempts=DOWNLOAD_ATTEMPTS, sleep=sleep)(_download, client, url, out / name)
    return sorted(wanted)


def follow_to_the_end(client, job_id: str, args, *, sleep=None) -> dict | None:
    """:func:`follow`, and on Ctrl-C a note that the job goes on and the command that gets back to
    it (then None)."""
    try:
        return follow(client, job_id, sleep=sleep)
    except KeyboardInterrupt:
        back = f"meshtex wait {job_id} --server {args.server}"
        if getattr(args, "out", None) is not None:
            back += f" --out {args.out}"
        print(
            f"\ninterrupted: job {job_id} goes on on the server. Follow it again with `{back}`, "
            f"or stop it with `meshtex cancel {job_id} --server {args.server}`.",
            file=sys.stderr,
        )
        return None


def finish(client, job: dict, args, *, sleep=None) -> int:
    """A job that has ended: its error (exit 1), or its artifacts downloaded and a JSON line (exit 0)."""
    if job["status"] != "succeeded":
        err = job.get("error") or {}
        print(f"error [{err.get('code', job['status'])}]: {err.get('message', '')}", file=sys.stderr)
        return 1
    out = out_of(args, job["id"])
    names = fetch_artifacts(client, job, out, sleep=sleep)
    print(json.dumps({"id": job["id"], "status": job["status"], "out": str(out), "artifacts": names}))
    return 0


def submit(args, *, transport=None, sleep=None) -> int:
    """One mesh (``args.mesh``, or the one path of the command's list): post, and with ``--wait``
    follow and download."""
    import httpx

    mesh = Path(args.mesh[0] if isinstance(args.mesh, list) else args.mesh)
    if not mesh.is_file():
        print(f"error [mesh_missing]: no such mesh: {mesh}", file=sys.stderr)
        return 2
    params = job_params(args)
    references = reference_files(params)
    missing = [str(p) for p in references if not p.is_file()]
    if missing:
        print(f"error [reference_missing]: no such image: {', '.join(missing)}", file=sys.stderr)
        return 2
    if args.wait and args.out is not None:
        try:
            claim_out(Path(args.out), None)  # before the job exists: never submit what cannot land
        except OutInUse as exc:
            print(f"error [out_in_use]: {exc}", file=sys.stderr)
            return 2
    # one key for every try of this POST: a retry after a lost answer cannot make a second job
    idempotency = {"Idempotency-Key": str(uuid.uuid4())}

    def post(client):
        with contextlib.ExitStack() as stack:
            files = [("file", (mesh.name, stack.enter_context(open(mesh, "rb"))))]
            files += [("reference", (p.name, stack.enter_context(open(p, "rb")))) for p in references]
            return _check(
                client.post("/v1/jobs", files=files, data={"params": json.dumps(params)}, headers=idempotency)
            )

    with connect(args, transport) as client:
        try:
            resp = retrying(attempts=POST_ATTEMPTS, sleep=sleep)(post, client)
        except (httpx.TransportError, Unavailable) as exc:
            print(f"error [unavailable]: {args.server} did not take the job ({exc})", file=sys.stderr)
            return 2
        if resp.status_code != 202:
            print_problem(resp)
            return 2
        job = resp.json()
        for warning in job.get("warnings") or []:
            print(f"warning [{warning['code']}]: {warning['message']}", file=sys.stderr)
        print(json.dumps({"id": job["id"], "status": job["status"]}))
        if not args.wait:
            return 0
        if args.out is not None:
            claim_out(Path(args.out), job["id"])
        ended = follow_to_the_end(client, job["id"], args, sleep=sleep)
        return 130 if ended is None else finish(client, ended, args, sleep=sleep)


def _download(client, url: str, target: Path) -> None:
    # with MESHTEX_ARTIFACT_REDIRECT the API answers 307 to a presigned URL (httpx drops the API key
    # on a redirect to another origin)
    with client.stream("GET", url, follow_redirects=True) as r:
        _check(r).raise_for_status()
        with open(target, "wb") as fh:
            for chunk in r.iter_bytes():
                fh.write(chunk)


def safe_artifacts(artifacts: dict[str, str], out: Path) -> dict[str, str]:
    """The artifacts to download: only names this service writes, only into ``out`` itself, only
    from the same server (a hostile or broken server cannot make ``submit`` write elsewhere)."""
    from service.domain.schemas import artifact_media_type

    keep = {}
    for name, url in artifacts.items():
        target = (out / name).resolve()
        if artifact_media_type(name) and target.parent == out.resolve() and str(url).startswith("/v1/jobs/"):
            keep[name] = url
        else:
            print(f"warning: skipping unexpected artifact {name[:80]!r}", file=sys.stderr)
    return keep


def follow(client, job_id: str, *, sleep=None) -> dict:
    """Read the job's SSE stream until its terminal event, resuming with Last-Event-ID when it drops,
    backing off (:func:`retrying`) while the server cannot be reached or answers 5xx/429."""
    from cli.progress import ProgressBar

    bar = ProgressBar()
    seen: dict[str, str] = {}
    try:
        while True:
            job = retrying(sleep=sleep)(_read_events, client, job_id, seen, bar)
            if job is not None:
                return job
            job = retrying(sleep=sleep)(lambda: _check(client.get(f"/v1/jobs/{job_id}")).json())
            if job["status"] in TERMINAL:
                return job
    finally:
        bar.close()


def _read_events(client, job_id: str, seen: dict[str, str], bar) -> dict | None:
    """The terminal event's job, or None when the stream ended before it."""
    headers = {"Last-Event-ID": seen["id"]} if "id" in seen else {}
    with client.stream("GET", f"/v1/jobs/{job_id}/events", headers=headers) as resp:
        _check(resp).raise_for_status()
        event: dict = {}
        for line in resp.iter_lines():
            if line.startswith("id: "):
                event["id"] = line[4:]
            elif line.startswith("event: "):
                event["type"] = line[7:]
            elif line.startswith("data: "):
                event["data"] = json.loads(line[6:])
            elif line == "" and "type" in event:
                if "id" in event:
                    seen["id"] = event["id"]
                if event["type"] == "progress":
                    p = event["data"]
                    bar(p.get("stage") or "", p.get("step", 0), p.get("total", 0), p.get("eta_s"))
                if event["type"] == "terminal":
                    return event["data"]
                event = {}
    return None


def problem_text(resp) -> str:
    """An error answer as plain sentences: ``error [code]: detail``, then each field's message."""
    try:
        body = resp.json()
    except ValueError:
        return f"error [http_{resp.status_code}]: {resp.text[:500]}"
    if not isinstance(body, dict):
        return f"error [http_{resp.status_code}]: {str(body)[:500]}"
    lines = [
        f"error [{body.get('code') or f'http_{resp.status_code}'}]: {body.get('detail') or body.get('title')}"
    ]
    for e in body.get("errors") or []:
        if isinstance(e, dict):
            lines.append(f"  {e.get('field', '?')}: {e.get('message', '')}")
    return "\n".join(lines)


def print_problem(resp) -> None:
    print(problem_text(resp), file=sys.stderr)
