"""The whole stack in separate processes on a real Redis: jobs over HTTP, SSE resume, cancel, a worker
killed with SIGKILL mid-job, ownership."""

from __future__ import annotations

import json
import time

import httpx
import pytest

from service.testing.harness import TERMINAL, wait_job
from service.testing.stack import FAST
from tests.integration.conftest import client
from tests.sse import parse_sse

pytestmark = [pytest.mark.integration, pytest.mark.slow]


def submit(c: httpx.Client, glb: bytes, **params) -> dict:
    resp = c.post(
        "/v1/jobs",
        files={"file": ("m.glb", glb), "params": (None, json.dumps({"prompt": "x", **FAST, **params}))},
    )
    assert resp.status_code == 202, resp.text
    return resp.json()


def wait(c: httpx.Client, job_id: str, statuses=TERMINAL, timeout=240, stage: str | None = None) -> dict:
    return wait_job(c, job_id, tuple(statuses), stage=stage, timeout=timeout)


def sse(
    c: httpx.Client, job_id: str, last_id: str | None = None, stop_after: int | None = None
) -> list[dict]:
    events = []
    headers = {"Last-Event-ID": last_id} if last_id else {}
    with c.stream("GET", f"/v1/jobs/{job_id}/events", headers=headers, timeout=120) as resp:
        for event in parse_sse(resp.iter_lines()):
            events.append(event)
            if stop_after is not None and len(events) >= stop_after:
                break
    return events


def test_job_over_http_end_to_end_and_sse_resume(api, workers, glb):
    workers.start("w-main")
    c = client(api)
    job = submit(c, glb, steps=30)
    first = sse(c, job["id"], stop_after=4)  # drop the connection mid-job
    rest = sse(c, job["id"], last_id=first[-1]["id"])
    whole = sse(c, job["id"])
    assert [e["id"] for e in first + rest] == [e["id"] for e in whole]  # no gap, no duplicate
    assert whole[-1]["event"] == "terminal" and whole[-1]["data"]["status"] == "succeeded"
    done = c.get(f"/v1/jobs/{job['id']}").json()
    glb_out = c.get(done["artifacts"]["model.glb"])
    assert glb_out.status_code == 200 and glb_out.content[:4] == b"glTF"
    ready = httpx.get(f"{api}/readyz").json()
    assert ready["status"] == "ready"


def test_cancel_while_queued_and_while_running(api, workers, glb, hold):
    c = client(api)
    hold.on("diffuse")  # the running job waits in its diffusion until it is canceled
    running = submit(c, glb)
    queued = submit(c, glb)
    wait(c, running["id"], statuses=("running",), stage="diffuse")
    assert c.post(f"/v1/jobs/{queued['id']}/cancel").json()["status"] == "canceled"
    c.post(f"/v1/jobs/{running['id']}/cancel")
    assert wait(c, running["id"])["status"] == "canceled"
    time.sleep(1.0)
    assert c.get(f"/v1/jobs/{queued['id']}").json()["started_at"] is None


def test_a_cancel_during_the_bake_ends_the_job_canceled(api, workers, glb, hold):
    """The bake has no denoising steps: its fits' progress reports check the cancel (and the deadline)."""
    c = client(api)
    hold.on("bake")
    job = submit(c, glb)
    wait(c, job["id"], statuses=("running",), stage="bake")
    asked = time.monotonic()
    c.post(f"/v1/jobs/{job['id']}/cancel")
    final = wait(c, job["id"])
    hold.off()
    assert final["status"] == "canceled" and time.monotonic() - asked < 10.0
    assert final["artifacts"] == {}


def test_a_worker_killed_mid_job_is_recovered(api, workers, glb, hold):
    c = client(api)
    workers.stop_all()
    victim = workers.start("w-victim")
    hold.on("diffuse")
    job = submit(c, glb)
    running = wait(c, job["id"], statuses=("running",), timeout=120, stage="diffuse")
    assert running["attempts"] == 1
    victim.kill9()  # no goodbye: its heartbeat just stops
    hold.off()
    workers.start("w-rescue")
    final = wait(c, job["id"], timeout=600)
    assert final["status"] == "succeeded" and final["attempts"] == 2, final


def test_another_key_cannot_see_the_job(api, glb):
    alice, bob = client(api, "alice"), client(api, "bob")
    job = submit(alice, glb)
    resp = bob.get(f"/v1/jobs/{job['id']}")
    assert resp.status_code == 404 and resp.headers["content-type"].startswith("application/problem+json")
    assert job["id"] not in [j["id"] for j in bob.get("/v1/jobs").json()["items"]]
    alice.post(f"/v1/jobs/{job['id']}/cancel")


def test_submit_command_follows_and_downloads(api, workers, glb, tmp_path):
    import os
    import subprocess
    import sys

    from service.testing.harness import ROOT
    from tests.integration.conftest import KEYS

    mesh = tmp_path / "m.glb"
    mesh.write_bytes(glb)
    out = tmp_path / "out"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "cli.main",
            "submit",
            str(mesh),
            "--prompt",
            "a donut",
            "--variant",
            "wood=a wooden donut",
            "--server",
            api,
            "--api-key",
            KEYS["alice"],
            "--params",
            json.dumps(FAST),
            "--wait",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout.strip().splitlines()[-1])["status"] == "succeeded"
    assert (out / "model.glb").read_bytes()[:4] == b"glTF"
    from engine.io.scene import glb_parts

    doc = json.loads(glb_parts((out / "model.glb").read_bytes())[0])  # the prompt and a variant
    assert [v["name"] for v in doc["extensions"]["KHR_materials_variants"]["variants"]] == ["default", "wood"]
    assert (out / "texture_wood.png").read_bytes()[:4] == b"\x89PNG"
    # the event stream's progress, a line a stage (stderr is not a terminal here)
    lines = [line.strip() for line in proc.stderr.splitlines() if " in " in line and line.endswith(" s")]
    assert any(line.startswith("diffuse: 3/3 in ") for line in lines), proc.stderr
    assert "it/s" not in proc.stderr


def test_sigterm_requeues_a_long_job_after_the_grace_period(api, workers, glb, hold):
    c = client(api)
    workers.stop_all()
    leaving = workers.start("w-leaving", MESHTEX_SHUTDOWN_GRACE_S="0.5")
    hold.on("diffuse")  # the job cannot finish within the grace period
    job = submit(c, glb)
    wait(c, job["id"], statuses=("running",), timeout=120, stage="diffuse")
    leaving.proc.terminate()  # SIGTERM: finish within the grace period, else put the job back
    leaving.proc.wait(timeout=60)
    assert c.get(f"/v1/jobs/{job['id']}").json()["status"] == "queued"
    hold.off()
    workers.start("w-after")
    final = wait(c, job["id"], timeout=600)
    assert final["status"] == "succeeded"
