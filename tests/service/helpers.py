"""What the service's, the worker's and the storage's test modules share (a helpers module, not a test
module): a job's POST, waiting for a job's status and for what the worker removes after it, a problem's
checks, a running record, a one-triangle OBJ."""

from __future__ import annotations

import io
import json
from collections.abc import Callable
from pathlib import Path

from service.domain.store import JobStore, now
from service.testing.harness import wait_job, wait_until
from service.testing.stack import auth

# the smallest mesh upload: one triangle, without UVs
OBJ = b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"


def post(
    client,
    data: bytes | None,
    params: dict | None,
    who="alice",
    name="mesh.glb",
    headers=None,
    part: str | None = None,
    **fields,
):
    """A multipart POST /v1/jobs (always multipart, even without a file part); the file goes in the
    part ``file`` (a mesh) or, for an images job, ``mask``."""
    parts = {k: (None, v) for k, v in fields.items()}
    if params is not None:
        parts["params"] = (None, json.dumps(params))
    if data is not None:
        part = part or ("mask" if fields.get("kind") == "images" else "file")
        parts[part] = (name, io.BytesIO(data), "application/octet-stream")
    return client.post("/v1/jobs", files=parts, headers={**auth(who), **(headers or {})})


def wait_for(
    client,
    job_id: str,
    statuses=("succeeded", "failed", "canceled"),
    who="alice",
    timeout=120,
    stage: str | None = None,
) -> dict:
    """The job's record once its status is one of ``statuses`` (and, with ``stage``, its stage that one)."""
    return wait_job(client, job_id, tuple(statuses), stage=stage, timeout=timeout, headers=auth(who))


def wait_gone(what: Path | Callable[[], bool], timeout: float = 30.0) -> None:
    """Wait until ``what`` (a path, or a check that says whether it is still there) is gone. A worker
    ends a job's record first and removes what the job leaves behind (its upload, its prepared file)
    after that, so a client that has seen the terminal status may still find them for a moment: a test
    of their removal waits for it rather than looking once."""
    there = what if callable(what) else Path(what).exists
    wait_until(lambda: not there(), timeout, f"{what} to be removed")


def assert_problem(resp, status: int, code: str) -> dict:
    assert resp.status_code == status, resp.text
    assert resp.headers["content-type"].startswith("application/problem+json")
    body = resp.json()
    assert body["code"] == code and body["status"] == status and body["detail"]
    return body


def running_job(store: JobStore, attempts: int, worker: str = "ghost") -> str:
    """A texture job's record, running on ``worker`` at its attempt ``attempts``; returns its id."""
    job_id = "5b0f1c3e-0000-4000-8000-000000000001"
    store.create(
        {
            "id": job_id,
            "owner": "o",
            "kind": "texture",
            "status": "queued",
            "created_at": now(),
            "params": {},
            "attempts": 0,
        }
    )
    assert store.transition(job_id, ["queued"], "running", worker=worker, attempts=attempts)
    return job_id
