"""Redis memory per job: the record, its indexes and its event stream, for sizing Redis.

One real `draft` job with the tiny model runs on the embedded stack (fakeredis); its record and event
stream are then written N times into a real redis-server, and ``used_memory`` is read before and after.

    .venv/bin/python bench/bench_redis_size.py --jobs 1000
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from _common import redis_server  # noqa: E402


def one_real_job() -> tuple[dict, list[tuple[str, dict]]]:
    import io

    from engine.io.glb import mesh_glb_bytes
    from engine.io.samples import torus
    from service.testing.stack import FAST, auth, make_stack

    with tempfile.TemporaryDirectory() as tmp:
        stack = make_stack(Path(tmp))
        try:
            stack.start_worker()
            mesh = torus(segments=16, rings=8, texture_size=32)
            data = mesh_glb_bytes(mesh, mesh.materials[0].image[..., :3])
            files = {
                "file": ("m.glb", io.BytesIO(data), "application/octet-stream"),
                "params": (None, json.dumps({"prompt": "a donut", **FAST, "quality": "draft"})),
            }
            job = stack.client.post("/v1/jobs", files=files, headers=auth("alice")).json()
            while (
                stack.client.get(f"/v1/jobs/{job['id']}", headers=auth("alice")).json()["status"]
                != "succeeded"
            ):
                time.sleep(0.2)
            store = stack.app.state.store
            return store.get(job["id"]), [(k, d) for _, k, d in store.read_events(job["id"], count=10_000)]
        finally:
            stack.close()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--jobs", type=int, default=1000)
    args = ap.parse_args()
    record, events = one_real_job()
    import redis

    from service.domain.store import JobStore

    with redis_server() as port:
        r = redis.Redis(port=port)
        store = JobStore(r)
        base = r.info("memory")["used_memory"]
        for _ in range(args.jobs):
            job = {**record, "id": str(uuid.uuid4())}
            store.create(job)
            for kind, data in events:
                store.add_event(job["id"], kind, data)
        used = r.info("memory")["used_memory"] - base
    print(
        json.dumps(
            {
                "jobs": args.jobs,
                "events_per_job": len(events),
                "record_json_bytes": len(json.dumps(record)),
                "redis_bytes_per_job": round(used / args.jobs),
                "redis_mb_per_1000_jobs": round(used / args.jobs * 1000 / 2**20, 2),
            }
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
