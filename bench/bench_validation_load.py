"""The API while uploads are being read: ``GET /v1/jobs`` latency of ``meshtex serve`` (API only, on a
``redis-server`` of its own, no worker: nothing but the uploads competes) with no upload in flight,
then while ``--uploads`` slow-to-read meshes (an OBJ of ``--faces`` faces) are posted at once, and what
those uploads got back.

``--tree DIR`` runs the server of another checkout (a ``git worktree`` of an older commit), so that
both come from one machine in one run:

    git worktree add /tmp/before <commit>
    .venv/bin/python bench/bench_validation_load.py --tree /tmp/before
    .venv/bin/python bench/bench_validation_load.py
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import free_port, redis_server

ROOT = Path(__file__).resolve().parents[1]


def grid_obj(n: int) -> bytes:
    lines = [f"v {i % (n + 1)} {i // (n + 1)} {(i * 7919) % 13 / 13:.3f}" for i in range((n + 1) ** 2)]
    for y in range(n):
        for x in range(n):
            a = y * (n + 1) + x + 1
            lines += [f"f {a} {a + 1} {a + n + 2}", f"f {a} {a + n + 2} {a + n + 1}"]
    return ("\n".join(lines) + "\n").encode()


def _latencies(base: str, seconds: float) -> list[float]:
    out = []
    with httpx.Client(base_url=base, timeout=30) as client:
        end = time.perf_counter() + seconds
        while time.perf_counter() < end:
            start = time.perf_counter()
            client.get("/v1/jobs?limit=5")
            out.append((time.perf_counter() - start) * 1000)
            time.sleep(0.02)
    return out


def _summary(ms: list[float]) -> dict:
    ms = sorted(ms)
    return {
        "requests": len(ms),
        "p50_ms": round(statistics.median(ms), 1),
        "p99_ms": round(ms[min(len(ms) - 1, int(0.99 * len(ms)))], 1),
        "max_ms": round(ms[-1], 1),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tree", type=Path, default=ROOT)
    ap.add_argument("--uploads", type=int, default=2)
    ap.add_argument("--faces", type=int, default=320_000)
    args = ap.parse_args()
    n = int((args.faces / 2) ** 0.5)
    body = grid_obj(n)
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    with redis_server() as redis_port, tempfile.TemporaryDirectory(prefix="meshtex-bench-") as tmp:
        env = {
            **os.environ,
            "PYTHONPATH": str(args.tree),
            "MESHTEX_REDIS_URL": f"redis://127.0.0.1:{redis_port}/0",
            "MESHTEX_ALLOW_INSECURE": "1",
            "MESHTEX_STORAGE_URL": f"file://{tmp}/data",
            "MESHTEX_MAX_ACTIVE_JOBS_PER_KEY": "1000",
            "MESHTEX_LOG_LEVEL": "warning",
        }
        server = subprocess.Popen(
            [sys.executable, "-m", "cli.main", "serve", "--host", "127.0.0.1", "--port", str(port)],
            cwd=args.tree,
            env=env,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        try:
            deadline = time.time() + 120
            while time.time() < deadline:
                try:
                    if httpx.get(f"{base}/healthz", timeout=2).status_code == 200:
                        break
                except httpx.HTTPError:
                    time.sleep(0.2)
            idle = _summary(_latencies(base, 3.0))
            results: list[dict] = []

            def upload() -> None:
                start = time.perf_counter()
                resp = httpx.post(
                    f"{base}/v1/jobs",
                    files={"file": ("grid.obj", body), "params": (None, json.dumps({"prompt": "x"}))},
                    timeout=300,
                )
                code = resp.json().get("code", "") if resp.status_code != 202 else ""
                results.append(
                    {"status": resp.status_code, "code": code, "seconds": time.perf_counter() - start}
                )

            threads = [threading.Thread(target=upload) for _ in range(args.uploads)]
            for t in threads:
                t.start()
            time.sleep(0.5)  # the bodies are in; their reads under way
            busy = _latencies(base, 4.0)
            for t in threads:
                t.join()
        finally:
            server.terminate()
            server.wait(30)
    report = {
        "tree": str(args.tree),
        "uploads": args.uploads,
        "faces": 2 * n * n,
        "upload_bytes": len(body),
        "get_idle": idle,
        "get_while_reading": _summary(busy),
        "uploads_answered": sorted((r["status"], r["code"], round(r["seconds"], 1)) for r in results),
    }
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
