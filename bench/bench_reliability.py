"""The reliability run: N tiny jobs over W worker processes on a real redis-server, one worker SIGKILLed
every few seconds and restarted. Every job must end in a terminal state, none twice, and every
succeeded job's artifacts must be complete.

    .venv/bin/python bench/bench_reliability.py --jobs 200 --workers 4 --kill-every 8
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tests.integration.conftest import free_port  # noqa: E402

ARTIFACTS = {
    "model.glb",
    "model.zip",
    "texture.png",
    "preview.png",
    "views.png",
    "metrics.json",
    "manifest.json",
}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--jobs", type=int, default=200)
    ap.add_argument("--workers", type=int, default=4)
    ap.add_argument("--kill-every", type=float, default=8.0)
    ap.add_argument("--timeout", type=float, default=3600)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="meshtex-reliability-"))
    rport, port = free_port(), free_port()
    redis = subprocess.Popen(
        [shutil.which("redis-server"), "--port", str(rport), "--save", "", "--appendonly", "no"],
        stdout=subprocess.DEVNULL,
    )
    env = {
        **os.environ,
        "PYTHONPATH": str(ROOT),
        "MESHTEX_REDIS_URL": f"redis://127.0.0.1:{rport}/0",
        "MESHTEX_STORAGE_URL": f"file://{tmp / 'data'}",
        "MESHTEX_ALLOW_INSECURE": "1",
        "MESHTEX_MAX_ACTIVE_JOBS_PER_KEY": str(args.jobs + 10),
        "MESHTEX_RATE_LIMIT_PER_MINUTE": "100000",
        "MESHTEX_WORKER_HEARTBEAT_S": "0.5",
        "MESHTEX_WORKER_TTL_S": "3",
        "MESHTEX_MAX_ATTEMPTS": "10",
        "MESHTEX_DEFAULT_MODEL": "tiny",
        "MESHTEX_DEVICE": "cpu",
    }

    def spawn(*cmd: str, log: str) -> subprocess.Popen:
        return subprocess.Popen(
            [sys.executable, "-m", "worker.cli", *cmd],
            env=env,
            cwd=ROOT,
            stdout=open(tmp / log, "ab"),
            stderr=subprocess.STDOUT,
        )

    api = spawn("serve", "--port", str(port), log="api.log")
    base = f"http://127.0.0.1:{port}"
    workers = {
        f"w{i}": spawn("worker", "--device", "cpu", "--name", f"w{i}-0", log=f"w{i}.log")
        for i in range(args.workers)
    }
    c = httpx.Client(base_url=base, timeout=60)
    for _ in range(600):
        try:
            if c.get("/healthz").status_code == 200:
                break
        except httpx.HTTPError:
            time.sleep(0.2)
    from engine.export import glb_bytes
    from engine.samples import torus

    mesh = torus(segments=12, rings=6, texture_size=16)
    data = glb_bytes(mesh, mesh.materials[0].image[..., :3])
    params = {
        "prompt": "x",
        "model": "tiny",
        "steps": 4,
        "resolution": 64,
        "views": 2,
        "texture_size": 512,
        "invert_steps": 1,
        "invert_texture_size": 64,
        "latent_texture_size": 64,
    }
    t0 = time.time()
    ids = []
    for _ in range(args.jobs):
        resp = c.post("/v1/jobs", files={"file": ("m.glb", data), "params": (None, json.dumps(params))})
        assert resp.status_code == 202, resp.text
        ids.append(resp.json()["id"])
    kills, rng, generation = 0, random.Random(0), 0
    next_kill = time.time() + args.kill_every
    finals: dict[str, dict] = {}
    while len(finals) < len(ids) and time.time() - t0 < args.timeout:
        if time.time() >= next_kill:
            slot = rng.choice(sorted(workers))
            workers[slot].send_signal(signal.SIGKILL)
            workers[slot].wait()
            generation += 1
            workers[slot] = spawn(
                "worker", "--device", "cpu", "--name", f"{slot}-{generation}", log=f"{slot}.log"
            )
            kills += 1
            next_kill = time.time() + args.kill_every
        page = c.get("/v1/jobs", params={"limit": 100}).json()
        cursor = page.get("next_cursor")
        items = page["items"]
        while cursor:
            page = c.get("/v1/jobs", params={"limit": 100, "cursor": cursor}).json()
            items += page["items"]
            cursor = page.get("next_cursor")
        for rec in items:
            if rec["status"] in ("succeeded", "failed", "canceled"):
                finals[rec["id"]] = rec
        time.sleep(1.0)
    seconds = time.time() - t0
    lost = [j for j in ids if j not in finals]
    complete = sum(
        1 for r in finals.values() if r["status"] == "succeeded" and set(r["artifacts"]) == ARTIFACTS
    )
    succeeded = sum(1 for r in finals.values() if r["status"] == "succeeded")
    # a job ran twice to the end if two attempts both finished: the terminal event would appear twice
    import redis as redis_lib

    from service.store import JobStore

    store = JobStore(redis_lib.Redis(port=rport))
    duplicates = sum(
        1
        for j in ids
        if sum(1 for _, kind, _ in store.read_events(j, count=10_000) if kind == "terminal") > 1
    )
    attempts = [r["attempts"] for r in finals.values()]
    for p in (api, *workers.values()):
        p.terminate()
    redis.kill()
    result = {
        "jobs": len(ids),
        "workers": args.workers,
        "kills": kills,
        "seconds": round(seconds, 1),
        "terminal": len(finals),
        "lost": len(lost),
        "duplicates": duplicates,
        "succeeded": succeeded,
        "succeeded_with_all_artifacts": complete,
        "failed": len(finals) - succeeded,
        "max_attempts_seen": max(attempts or [0]),
        "jobs_retried": sum(1 for a in attempts if a > 1),
    }
    print(json.dumps(result))
    ok = not lost and not duplicates and complete == succeeded
    print("PASS" if ok else "FAIL")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
