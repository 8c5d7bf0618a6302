"""``meshtex submit``: post a mesh and a prompt, follow the event stream with a progress bar, download."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path


def _headers(args) -> dict[str, str]:
    key = args.api_key or os.environ.get("MESHTEX_API_KEY")
    return {"Authorization": f"Bearer {key}"} if key else {}


def submit(args) -> int:
    import httpx

    params = {"prompt": args.prompt, **json.loads(args.params)}
    base = args.server.rstrip("/")
    with httpx.Client(
        base_url=base, headers=_headers(args), timeout=httpx.Timeout(60.0, read=None)
    ) as client:
        with open(args.mesh, "rb") as fh:
            resp = client.post(
                "/v1/jobs", files={"file": (Path(args.mesh).name, fh)}, data={"params": json.dumps(params)}
            )
        if resp.status_code != 202:
            _problem(resp)
            return 2
        job = resp.json()
        print(json.dumps({"id": job["id"], "status": job["status"]}))
        if not args.wait:
            return 0
        job = follow(client, job["id"])
        if job["status"] != "succeeded":
            err = job.get("error") or {}
            print(f"error [{err.get('code', job['status'])}]: {err.get('message', '')}", file=sys.stderr)
            return 1
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        wanted = safe_artifacts(job["artifacts"], out)
        for name, url in wanted.items():
            with client.stream("GET", url) as r:
                r.raise_for_status()
                with open(out / name, "wb") as fh:
                    for chunk in r.iter_bytes():
                        fh.write(chunk)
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


def safe_artifacts(artifacts: dict[str, str], out: Path) -> dict[str, str]:
    """The artifacts to download: only names this service writes, only into ``out`` itself, only
    from the same server (a hostile or broken server cannot make ``submit`` write elsewhere)."""
    from service.domain.schemas import ARTIFACTS

    keep = {}
    for name, url in artifacts.items():
        target = (out / name).resolve()
        if name in ARTIFACTS and target.parent == out.resolve() and str(url).startswith("/v1/jobs/"):
            keep[name] = url
        else:
            print(f"warning: skipping unexpected artifact {name[:80]!r}", file=sys.stderr)
    return keep


def follow(client, job_id: str, *, sleep=None) -> dict:
    """Read the job's SSE stream until its terminal event (resuming with Last-Event-ID on a drop), backing
    off exponentially (0.5 s doubling to 30 s) while the server cannot be reached or answers 5xx/429."""
    import time

    import httpx

    from service.cli.progress import ProgressBar

    sleep = sleep or time.sleep
    last_id = None
    bar = ProgressBar()
    delay = 0.0
    while True:
        if delay:
            sleep(delay)
        headers = {"Last-Event-ID": last_id} if last_id else {}
        try:
            with client.stream("GET", f"/v1/jobs/{job_id}/events", headers=headers) as resp:
                if resp.status_code == 429 or resp.status_code >= 500:
                    raise httpx.TransportError(f"HTTP {resp.status_code}")
                resp.raise_for_status()
                delay = 0.0
                event = {}
                for line in resp.iter_lines():
                    if line.startswith("id: "):
                        event["id"] = line[4:]
                    elif line.startswith("event: "):
                        event["type"] = line[7:]
                    elif line.startswith("data: "):
                        event["data"] = json.loads(line[6:])
                    elif line == "" and "type" in event:
                        last_id = event.get("id", last_id)
                        if event["type"] == "progress":
                            p = event["data"]
                            bar(p.get("stage") or "", p.get("step", 0), p.get("total", 0), p.get("eta_s"))
                        if event["type"] == "terminal":
                            bar.close()
                            return event["data"]
                        event = {}
        except httpx.TransportError:
            delay = min(30.0, max(0.5, delay * 2))
            continue
        try:
            resp = client.get(f"/v1/jobs/{job_id}")
        except httpx.TransportError:
            delay = min(30.0, max(0.5, delay * 2))
            continue
        if resp.status_code == 429 or resp.status_code >= 500:
            delay = min(30.0, max(0.5, delay * 2))
            continue
        job = resp.json()
        if job["status"] in ("succeeded", "failed", "canceled"):
            return job


def _problem(resp) -> None:
    try:
        body = resp.json()
        print(f"error [{body.get('code')}]: {body.get('detail')} {body.get('errors') or ''}", file=sys.stderr)
    except ValueError:
        print(f"error [http_{resp.status_code}]: {resp.text[:500]}", file=sys.stderr)
