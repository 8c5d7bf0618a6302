"""Throughput of ``meshtex serve`` (embedded: a preparation thread and a model thread) on distinct meshes
that need an unwrap, with ``tiny``: after a warm-up job, one job alone takes T1; then 4 jobs posted at
once take T4 (first post to last end). With preparation overlapping the model work, T4 is under 4 x T1;
the target is T4 <= 0.8 x 4 x T1.

The meshes are OBJs without UVs (rough tori of ``--faces`` faces, each with its own seed), so every job
unwraps (xatlas, seconds here); the job's model work is set with ``--steps`` and ``--views`` so that the
two steps take comparable time.

    .venv/bin/python bench/bench_throughput.py [--faces 12000] [--steps 12] [--views 4] [--port PORT]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
from _common import ROOT, machine

from service.testing.harness import free_port, wait_http

TARGET = 0.8


def write_obj(path: Path, faces: int, seed: int) -> Path:
    from engine.io.samples import rough_torus

    mesh = rough_torus(faces, seed=seed)
    lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in mesh.vertices]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in mesh.faces]
    path.write_text("\n".join(lines) + "\n")
    return path


def post(client: httpx.Client, mesh: Path, params: dict) -> str:
    with mesh.open("rb") as fh:
        resp = client.post(
            "/v1/jobs", files={"file": (mesh.name, fh, "model/obj")}, data={"params": json.dumps(params)}
        )
    resp.raise_for_status()
    return resp.json()["id"]


def wait(client: httpx.Client, ids: list[str], timeout: float = 1800) -> list[dict]:
    deadline = time.monotonic() + timeout
    done: dict[str, dict] = {}
    while len(done) < len(ids):
        if time.monotonic() > deadline:
            raise TimeoutError(f"jobs still running: {set(ids) - set(done)}")
        for i in ids:
            if i not in done:
                job = client.get(f"/v1/jobs/{i}").json()
                if job["status"] in ("succeeded", "failed", "canceled"):
                    if job["status"] != "succeeded":
                        raise RuntimeError(f"job {i} {job['status']}: {job.get('error')}")
                    done[i] = job
        time.sleep(0.1)
    return [done[i] for i in ids]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--faces", type=int, default=12_000)
    ap.add_argument("--steps", type=int, default=12)
    ap.add_argument("--views", type=int, default=4)
    ap.add_argument("--port", type=int, default=0, help="default: a free one")
    ap.add_argument("--device", default="cpu", help="the embedded worker threads' device (cpu, cuda:0)")
    ap.add_argument("--json", type=Path, help="write the figures here")
    args = ap.parse_args()
    args.port = args.port or free_port()
    params = {
        "prompt": "a stone ring",
        "model": "tiny",
        "steps": args.steps,
        "views": args.views,
        "resolution": 128,
        "texture_size": 512,
        "invert": False,
        "fill_views": 0,
        "uv": "unwrap",
        "outputs": ["glb"],
    }
    with tempfile.TemporaryDirectory(prefix="meshtex-bench-") as tmp:
        meshes = [write_obj(Path(tmp) / f"ring{i}.obj", args.faces, seed=i) for i in range(6)]
        env = {
            **os.environ,
            "MESHTEX_STORAGE_URL": f"file://{tmp}/data",
            "MESHTEX_DEFAULT_MODEL": "tiny",
            "MESHTEX_MAX_ACTIVE_JOBS_PER_KEY": "16",
            "MESHTEX_DEVICE": args.device,
        }
        env.pop("MESHTEX_REDIS_URL", None)
        server = subprocess.Popen(
            [
                str(Path(sys.executable).parent / "meshtex"),
                "serve",
                "--port",
                str(args.port),
                "--device",
                args.device,
            ],
            cwd=ROOT,
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        try:
            client = httpx.Client(base_url=f"http://127.0.0.1:{args.port}", timeout=60)
            wait_http(f"http://127.0.0.1:{args.port}", "/readyz", 120)
            wait(client, [post(client, meshes[0], params)])  # warm-up: the model loads, caches fill
            t0 = time.monotonic()
            one = wait(client, [post(client, meshes[1], params)])[0]
            t1 = time.monotonic() - t0
            t0 = time.monotonic()
            ids = [post(client, m, params) for m in meshes[2:6]]
            jobs = wait(client, ids)
            t4 = time.monotonic() - t0
        finally:
            server.terminate()
            server.wait(timeout=60)
    prep_s = [j["metrics"]["prepared"]["seconds"] for j in [one, *jobs]]
    uv = [j["metrics"]["seconds"]["uv"] for j in [one, *jobs]]
    out = {
        "machine": machine(),
        "device": args.device,
        # where the jobs ran, as their manifests say (not the flag echoed)
        "devices_used": sorted(
            {(j["metrics"].get("memory") or {}).get("device") for j in [one, *jobs]} - {None}
        ),
        "faces": args.faces,
        "params": params,
        "t1_s": round(t1, 2),
        "t4_s": round(t4, 2),
        "ratio_t4_to_4t1": round(t4 / (4 * t1), 3),
        "target": TARGET,
        "verdict": "pass" if t4 <= TARGET * 4 * t1 else "FAIL",
        "prep_step_s": [round(x, 2) for x in prep_s],
        "uv_s": [round(x, 2) for x in uv],
        "methods": [j["metrics"].get("uv", {}).get("method") for j in [one, *jobs]],
    }
    print(json.dumps(out, indent=1))
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
