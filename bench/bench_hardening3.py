"""The third hardening round's findings against a running service: each crafted upload or request is
sent, and the table gives what it got (the status and code at upload, or the job's end and the seconds
to it; a cancel sent ``--cancel-after`` seconds into a job that runs), while a probe reads
``GET /v1/jobs/{id}`` every 20 ms the whole time (its p50 / p99 / max during each case).

``--layout dev``: ``meshtex serve`` with its embedded Redis and worker threads (one process).
``--layout farm``: a ``redis-server``, the API, a preparation worker and a model worker, each a process.

    .venv/bin/python bench/bench_hardening3.py --layout dev
    .venv/bin/python bench/bench_hardening3.py --layout farm
"""

from __future__ import annotations

import argparse
import io
import json
import statistics
import tempfile
import threading
import time
import zipfile
from pathlib import Path

import httpx
from _common import ROOT  # noqa: F401 (puts the checkout on the path)

from service.testing.harness import Proc, RedisServer, service_env, start_api, wait_until
from service.testing.hostile_corpus import jpeg_base_colour_glb, scan_bomb
from service.testing.hostile_corpus import textured_scene_glb as scene_glb

WINDOW_S = 3.0  # each case's reads last at least this long
FAST = {"model": "tiny", "steps": 3, "views": 4, "resolution": 128, "invert_steps": 2, "fill_views": 0}


def _zip(name: str, data: bytes) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr(name, data)
    return buf.getvalue()


def cases() -> list[dict]:
    stacked = "v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 0 1\n" + "f 1/1 2/2 3/3\n" * 20_000
    slots = "v 0 0 0\nv 1 0 0\nv 0 1 0\n" + "".join(f"usemtl m{i}\nf 1 2 3\n" for i in range(4000))
    looks = [{"name": f"look{i}", "prompt": "x"} for i in range(7)]  # and the prompt: 8 looks
    return [
        {
            "finding": "1 stacked faces",
            "file": ("m.zip", _zip("m.obj", stacked.encode())),
            "params": {"uv": "keep"},
        },
        {"finding": "2 materials (OBJ slots)", "file": ("m.obj", slots.encode()), "params": {}},
        {
            "finding": "2 materials, texture 4096",
            "file": ("s.glb", scene_glb(64, 1, 64)),
            "params": {"texture_size": 4096},
        },
        {"finding": "3 mask scans", "mask": ("m.jpg", scan_bomb(2000, 8192)), "params": {}},
        {
            "finding": "4 base colour scans",
            "file": ("b.glb", jpeg_base_colour_glb(scan_bomb(1000, 2048))),
            "params": {},
        },
        {
            "finding": "5 bake of 8 materials",
            "file": ("e.glb", scene_glb(8, 1, 8)),
            "params": {"texture_size": 2048},
            "cancel": True,
        },
        {"finding": "5 10,000 primitives, 2 nodes", "file": ("p.glb", scene_glb(10_000, 2, 1)), "params": {}},
        {
            "finding": "5 plan_scene_uv, 50 primitives x 400 nodes",
            "file": ("p.glb", scene_glb(50, 400, 50)),
            "params": {},
            "cancel": True,
        },
        {
            "finding": "8 latent 2048, order 2, 8 looks",
            "file": ("e.glb", scene_glb(1, 1, 1)),
            "params": {"latent_texture_size": 2048, "sh_order": 2, "variants": looks},
        },
    ]


class Probe(threading.Thread):
    """GET /v1/jobs/{id} every 20 ms; ``mark`` starts a new window of latencies."""

    def __init__(self, base: str, job_id: str) -> None:
        super().__init__(daemon=True)
        self.base, self.job_id, self.stop, self.windows = base, job_id, threading.Event(), [[]]

    def run(self) -> None:
        with httpx.Client(base_url=self.base, timeout=60) as client:
            while not self.stop.is_set():
                start = time.perf_counter()
                client.get(f"/v1/jobs/{self.job_id}")
                self.windows[-1].append(1000 * (time.perf_counter() - start))
                time.sleep(max(0.0, 0.02 - (time.perf_counter() - start)))

    def mark(self) -> list[float]:
        done = self.windows[-1]
        self.windows.append([])
        return done


def _summary(ms: list[float]) -> str:
    if not ms:
        return "-"
    ms = sorted(ms)
    return f"{statistics.median(ms):.1f} / {ms[min(len(ms) - 1, int(0.99 * len(ms)))]:.1f} / {ms[-1]:.1f} ms"


def run_case(base: str, case: dict, cancel_after: float, timeout: float) -> dict:
    params = {"prompt": "x", **FAST, **case["params"]}
    if case.get("mask"):
        parts = {"kind": (None, "images"), "params": (None, json.dumps({"prompts": ["x"], "model": "tiny"}))}
        parts["mask"] = case["mask"]
        sent = len(case["mask"][1])
    else:
        parts = {"params": (None, json.dumps(params)), "file": case["file"]}
        sent = len(case["file"][1])
    start = time.perf_counter()
    resp = httpx.post(f"{base}/v1/jobs", files=parts, timeout=timeout)
    out = {"finding": case["finding"], "bytes": sent, "upload_s": round(time.perf_counter() - start, 2)}
    if resp.status_code != 202:
        return {**out, "answer": f"{resp.status_code} {resp.json().get('code')}"}
    job = resp.json()["id"]
    canceled_at = None
    while time.perf_counter() - start < timeout:
        rec = httpx.get(f"{base}/v1/jobs/{job}", timeout=30).json()
        if rec["status"] in ("succeeded", "failed", "canceled"):
            code = (rec.get("error") or {}).get("code", "")
            took = time.perf_counter() - (canceled_at or start)
            what = f"after a cancel in {out['stage_at_cancel']}" if canceled_at else "after the upload"
            return {**out, "answer": f"202, then {rec['status']} {code} {took:.1f} s {what}".strip()}
        if case.get("cancel") and canceled_at is None and time.perf_counter() - start > cancel_after:
            httpx.post(f"{base}/v1/jobs/{job}/cancel", timeout=30)
            canceled_at, out["stage_at_cancel"] = time.perf_counter(), rec["progress"].get("stage")
        time.sleep(0.2)
    return {
        **out,
        "answer": f"202, still {rec['status']} ({rec['progress'].get('stage')}) at {timeout:.0f} s",
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--layout", choices=("dev", "farm"), default="dev")
    ap.add_argument("--cancel-after", type=float, default=8.0)
    ap.add_argument("--timeout", type=float, default=120.0)
    ap.add_argument("--only", default="", help="run the cases whose finding starts with this")
    args = ap.parse_args()
    procs: list[Proc] = []
    redis = None
    with tempfile.TemporaryDirectory(prefix="meshtex-bench-") as tmp:
        extra = {"MESHTEX_MAX_ACTIVE_JOBS_PER_KEY": "1000", "MESHTEX_RATE_LIMIT_PER_MINUTE": "1000"}
        if args.layout == "farm":
            redis = RedisServer().start()
            extra["MESHTEX_ALLOW_INSECURE"] = "1"  # no keys: the bench posts as anyone
            env = service_env(
                redis.url, f"file://{tmp}/data", MESHTEX_PREP_QUEUE_NAME="meshtex-prep", **extra
            )
            procs.append(
                Proc(["worker", "--queues", "prep", "--name", "prep-1"], env, Path(tmp) / "prep.log").start()
            )
            procs.append(Proc(["worker", "--name", "gpu-1"], env, Path(tmp) / "gpu.log").start())
        else:
            env = service_env(None, f"file://{tmp}/data", **extra)
        api, base = start_api(env, Path(tmp) / "api.log")
        procs.append(api)
        try:
            wait_until(
                lambda: httpx.get(f"{base}/readyz", timeout=5).status_code == 200, 120, "a model worker"
            )
            first = httpx.post(
                f"{base}/v1/jobs",
                files={
                    "params": (None, json.dumps({"prompt": "x", **FAST})),
                    "file": ("e.glb", scene_glb(1, 1, 1)),
                },
                timeout=60,
            ).json()["id"]

            def finished() -> bool:
                return httpx.get(f"{base}/v1/jobs/{first}", timeout=5).json()["status"] == "succeeded"

            wait_until(finished, 300, "the probe's job")  # then nothing but the cases runs
            probe = Probe(base, first)
            probe.start()
            time.sleep(WINDOW_S)
            rows = [{"finding": "(idle)", "answer": "", "get": _summary(probe.mark())}]
            for case in cases():
                if not case["finding"].startswith(args.only):
                    continue
                start = time.perf_counter()
                row = run_case(base, case, args.cancel_after, args.timeout)
                time.sleep(max(0.0, WINDOW_S - (time.perf_counter() - start)))  # enough reads for a p99
                rows.append({**row, "get": _summary(probe.mark())})
                print(json.dumps(rows[-1]), flush=True)
            probe.stop.set()
        finally:
            for proc in procs:
                proc.stop()
            if redis is not None:
                redis.stop()
    print(f"\n| finding (bytes sent) | answer | GET /v1/jobs/{{id}} p50 / p99 / max |  [{args.layout}]")
    for r in rows:
        print(f"| {r['finding']} ({r.get('bytes', '-')}) | {r['answer']} | {r['get']} |")


if __name__ == "__main__":
    main()
