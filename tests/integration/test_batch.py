"""``meshtex submit`` of a folder: five meshes, one broken, two jobs in flight against a key's cap of one
(its 429s waited out), the batch killed half-way and run again: nothing is submitted twice."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from engine.io.glb import mesh_glb_bytes
from engine.io.samples import torus
from service.testing.harness import ROOT, wait_job, wait_until
from service.testing.stack import FAST
from tests.integration.conftest import KEYS, client, integration_env

pytestmark = [pytest.mark.integration, pytest.mark.slow]
LIGHT = {**FAST, "steps": 1, "views": 2, "invert": False, "fill_views": 0, "outputs": ["glb"]}


@pytest.fixture(scope="module")
def env(redis_url, tmp_path_factory):
    # one job at a time per key, and a 429 that asks for a second's wait
    extra = {"MESHTEX_MAX_ACTIVE_JOBS_PER_KEY": "1", "MESHTEX_ACTIVE_JOBS_RETRY_AFTER_S": "1"}
    return integration_env(redis_url, tmp_path_factory.mktemp("data"), **extra)


def command(api: str, folder, out) -> list[str]:
    return [
        sys.executable, "-m", "cli.main", "submit", str(folder), "--prompt", "a donut",
        "--server", api, "--api-key", KEYS["alice"], "--params", json.dumps(LIGHT),
        "--concurrency", "2", "--out", str(out),
    ]  # fmt: skip


def entries(out) -> dict[str, dict]:
    path = out / "batch.json"
    return (
        {e["mesh"].rsplit("/", 1)[-1]: e for e in json.loads(path.read_text())["meshes"]}
        if path.is_file()
        else {}
    )


def test_a_batch_killed_half_way_resumes_and_submits_nothing_twice(api, workers, hold, tmp_path):
    folder, out = tmp_path / "assets", tmp_path / "out"
    folder.mkdir()
    for i in range(4):
        mesh = torus(segments=12 + 2 * i, rings=6, texture_size=32)
        (folder / f"m{i}.glb").write_bytes(mesh_glb_bytes(mesh, mesh.materials[0].image[..., :3]))
    (folder / "broken.glb").write_bytes(b"glTF\x02\x00\x00\x00" + b"\x00" * 16)  # a header, nothing behind
    workers.start("w-batch")
    c = client(api)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}

    # the first run: one job held in its diffusion, the next mesh's POST answered 429 meanwhile
    hold.on("diffuse")
    first = subprocess.Popen(command(api, folder, out), cwd=ROOT, env=env, stderr=subprocess.PIPE, text=True)
    try:
        wait_until(lambda: any(e.get("job_id") for e in entries(out).values()), 60, "a job submitted")
        [held] = [e for e in entries(out).values() if e.get("job_id")]
        wait_job(c, held["job_id"], ("running",), stage="diffuse", timeout=60)
        wait_until(
            lambda: entries(out).get("broken.glb", {}).get("status") == "rejected", 30, "the broken one"
        )
    finally:
        first.kill()
        first.wait(timeout=30)
    assert len(c.get("/v1/jobs").json()["items"]) == 1  # the cap held the other POST back, unrefused
    hold.off()

    # the second run: the held job is followed by its id, the rest submitted, the broken one skipped
    second = subprocess.run(
        command(api, folder, out), cwd=ROOT, env=env, capture_output=True, text=True, timeout=240
    )
    assert second.returncode == 1, second.stderr  # how many failed
    summary = json.loads(second.stdout.strip().splitlines()[-1])
    assert (summary["succeeded"], summary["failed"]) == (4, 1)
    done = entries(out)
    assert done["broken.glb"]["status"] == "rejected" and done["broken.glb"]["error_code"] == "parse_error"
    for i in range(4):
        e = done[f"m{i}.glb"]
        assert e["status"] == "succeeded" and "model.glb" in e["outputs"], e
        assert (out / f"m{i}" / "model.glb").read_bytes()[:4] == b"glTF"
    held_mesh = next(name for name, e in done.items() if e.get("job_id") == held["job_id"])
    assert held_mesh in [f"m{i}.glb" for i in range(4)]
    jobs = c.get("/v1/jobs").json()["items"]
    assert len(jobs) == 4 and all(j["status"] == "succeeded" for j in jobs)  # none submitted twice

    # a third run has nothing left to do
    third = subprocess.run(
        command(api, folder, out), cwd=ROOT, env=env, capture_output=True, text=True, timeout=120
    )
    assert third.returncode == 1 and third.stderr.count("(done before)") == 4, third.stderr
    assert len(c.get("/v1/jobs").json()["items"]) == 4
