"""CPU of idle event streams in dev mode (``meshtex serve`` with its in-process Redis): N streams open
on one job held in its diffusion (``MESHTEX_HOLD_FILE``), the API process's CPU seconds from
``/proc`` over a window. No target; issue 32's finding 13.

Usage: .venv/bin/python bench/bench_sse_dev.py [--streams 100] [--seconds 10]
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import threading
import time
from pathlib import Path

import httpx
from _common import machine

from engine.io.glb import mesh_glb_bytes
from engine.io.samples import torus
from service.testing.harness import service_env, start_api


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().split()
    return (int(fields[13]) + int(fields[14])) / os.sysconf("SC_CLK_TCK")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--streams", type=int, default=100)
    ap.add_argument("--seconds", type=float, default=10.0)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="meshtex-bench-sse-"))
    (tmp / "hold").write_text("diffuse")
    env = service_env(
        None,
        f"file://{tmp}/d",
        MESHTEX_SSE_PING_S="2",
        MESHTEX_MAX_EVENT_STREAMS=str(args.streams + 10),
        MESHTEX_MAX_EVENT_STREAMS_PER_KEY=str(args.streams + 10),
        MESHTEX_HOLD_FILE=str(tmp / "hold"),
    )
    proc, base = start_api(env, tmp / "serve.log", ready_path="/readyz")
    stop = threading.Event()
    try:
        mesh = torus(segments=8, rings=4, texture_size=16)
        files = {
            "file": ("m.glb", mesh_glb_bytes(mesh, mesh.materials[0].image[..., :3])),
            "params": (None, json.dumps({"prompt": "x", "model": "tiny", "steps": 200})),
        }
        job = httpx.post(base + "/v1/jobs", files=files).json()

        def one() -> None:
            with httpx.Client(timeout=None) as c, c.stream("GET", f"{base}/v1/jobs/{job['id']}/events") as r:
                for _ in r.iter_lines():
                    if stop.is_set():
                        return

        for _ in range(args.streams):
            threading.Thread(target=one, daemon=True).start()
        time.sleep(12)  # the streams open and the job reaches its hold
        opened = [
            line for line in httpx.get(base + "/metrics").text.splitlines() if line.startswith("meshtex_sse")
        ]
        before = cpu_seconds(proc.proc.pid)
        time.sleep(args.seconds)
        used = cpu_seconds(proc.proc.pid) - before
        print(
            json.dumps(
                {
                    "benchmark": "sse_dev",
                    "machine": machine(),
                    "streams": args.streams,
                    "open": opened,
                    "seconds": args.seconds,
                    "api_cpu_s": round(used, 2),
                    "cores": round(used / args.seconds, 3),
                },
                indent=2,
            )
        )
    finally:
        stop.set()
        proc.stop()


if __name__ == "__main__":
    main()
