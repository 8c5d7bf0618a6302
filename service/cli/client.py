"""``meshtex submit``: post a mesh and a prompt, follow the event stream with a progress bar, download."""

from __future__ import annotations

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
    from service.cli.params import param_values
    from service.domain.schemas import TextureJobParams

    return {**json.loads(args.params), **param_values(args, TextureJobParams)}


def submit(args, *, transport=None, sleep=None) -> int:
    import httpx

    params = job_params(args)
    base = args.server.rstrip("/")
    # one key for every try of this POST: a retry after a lost answer cannot make a second job
    idempotency = {"Idempotency-Key": str(uuid.uuid4())}

    def post(client):
        with open(args.mesh, "rb") as fh:
            return _check(
                client.post(
                    "/v1/jobs",
                    files={"file": (Path(args.mesh).name, fh)},
                    data={"params": json.dumps(params)},
                    headers=idempotency,
                )
            )

    with httpx.Client(
        base_url=base, headers=_headers(args), timeout=httpx.Timeout(60.0, read=None), transport=transport
    ) as client:
        try:
            resp = retrying(attempts=POST_ATTEMPTS, sleep=sleep)(post, client)
        except (httpx.TransportError, Unavailable) as exc:
            print(f"error [unavailable]: {base} did not take the job ({exc})", file=sys.stderr)
            return 2
        if resp.status_code != 202:
            _problem(resp)
            return 2
        job = resp.json()
        print(json.dumps({"id": job["id"], "status": job["status"]}))
        if not args.wait:
            return 0
        job = follow(client, job["id"], sleep=sleep)
        if job["status"] != "succeeded":
            err = job.get("error") or {}
            print(f"error [{err.get('code', job['status'])}]: {err.get('message', '')}", file=sys.stderr)
            return 1
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        wanted = safe_artifacts(job["artifacts"], out)
        for name, url in wanted.items():
            retrying(attempts=DOWNLOAD_ATTEMPTS, sleep=sleep)(_download, client, url, out / name)
        print(
            json.dumps(
                {
                    "id": job["id"],
                    "status": job["status"],
                    "out": str(out),
                    "artifacts": sorted(wanted),
                }
            )
        )
        return 0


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
    from service.cli.progress import ProgressBar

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


def _problem(resp) -> None:
    try:
        body = resp.json()
        print(f"error [{body.get('code')}]: {body.get('detail')} {body.get('errors') or ''}", file=sys.stderr)
    except ValueError:
        print(f"error [http_{resp.status_code}]: {resp.text[:500]}", file=sys.stderr)
