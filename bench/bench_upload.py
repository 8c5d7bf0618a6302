"""Upload throughput of a large file into the store, file:// against s3:// (moto's S3 server), and the
API process's memory growth while it streams.

The file is random bytes sent as a texture upload: the whole body streams through the multipart
parser into the store (an S3 multipart upload in parts of MESHTEX_STORAGE_PART_BYTES) and into the local
validation spool, then the format check refuses it (415) and the objects are deleted. So the figure is
the streaming path alone; mesh validation is a separate cost that grows with the mesh, not the bytes.

    .venv/bin/python bench/bench_upload.py --mb 100 --repeat 2
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from service.testing.harness import free_port, wait_http  # noqa: E402
from service.testing.s3server import s3_server  # noqa: E402


def _status(pid: int) -> dict[str, float]:
    out = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key, _, value = line.partition(":")
        if key in ("VmRSS", "VmHWM"):
            out[key] = int(value.split()[0]) / 1024.0
    return out


def _body(path: Path, boundary: str, chunk: int = 1 << 20):
    head = (
        f'--{boundary}\r\nContent-Disposition: form-data; name="params"\r\n\r\n'
        + json.dumps({"prompt": "bench", "model": "tiny"})
        + f'\r\n--{boundary}\r\nContent-Disposition: form-data; name="file"; filename="big.bin"\r\n'
        "Content-Type: application/octet-stream\r\n\r\n"
    ).encode()
    yield head
    with open(path, "rb") as fh:
        while data := fh.read(chunk):
            yield data
    yield f"\r\n--{boundary}--\r\n".encode()


def run(store: str, url: str, env: dict, payload: Path, repeat: int) -> dict:
    port = free_port()
    proc_env = {
        **os.environ,
        **env,
        "PYTHONPATH": str(ROOT),
        "MESHTEX_STORAGE_URL": url,
        "MESHTEX_MAX_UPLOAD_BYTES": str(payload.stat().st_size * 2),
        "MESHTEX_DEFAULT_MODEL": "tiny",
        "MESHTEX_DEVICE": "cpu",
    }
    proc = subprocess.Popen(
        [sys.executable, "-m", "cli.main", "serve", "--port", str(port)],
        env=proc_env,
        cwd=tempfile.mkdtemp(prefix="meshtex-bench-api-"),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    base = f"http://127.0.0.1:{port}"
    try:
        wait_http(base, "/readyz", 120)
        time.sleep(2.0)  # let the worker thread settle after loading its model
        before = _status(proc.pid)
        seconds = []
        for _ in range(repeat):
            boundary = os.urandom(8).hex()
            t0 = time.perf_counter()
            resp = httpx.post(
                f"{base}/v1/jobs",
                content=_body(payload, boundary),
                headers={"Content-Type": f"multipart/form-data; boundary={boundary}"},
                timeout=600,
            )
            seconds.append(time.perf_counter() - t0)
            assert resp.status_code == 415, resp.text  # streamed in full, then refused by the format check
        after = _status(proc.pid)
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    mb = payload.stat().st_size / 2**20
    median = statistics.median(seconds)
    return {
        "store": store,
        "mb": round(mb, 1),
        "median_s": round(median, 2),
        "min_s": round(min(seconds), 2),
        "mb_per_s": round(mb / median, 1),
        "rss_before_mb": round(before["VmRSS"], 1),
        "peak_growth_mb": round(after["VmHWM"] - before["VmHWM"], 1)
        if after["VmHWM"] > before["VmHWM"]
        else 0.0,
        "rss_growth_mb": round(after["VmRSS"] - before["VmRSS"], 1),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--mb", type=int, default=100)
    ap.add_argument("--repeat", type=int, default=2)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="meshtex-bench-") as tmp:
        payload = Path(tmp) / "big.bin"
        with open(payload, "wb") as fh:
            for _ in range(args.mb):
                fh.write(os.urandom(1 << 20))
        rows = [run("file", f"file://{tmp}/store", {}, payload, args.repeat)]
        with s3_server("meshtex-bench") as s3:
            rows.append(run("s3 (moto)", "s3://meshtex-bench/jobs", s3.env, payload, args.repeat))
    for row in rows:
        print(json.dumps(row))
    ratio = rows[0]["median_s"] and rows[1]["median_s"] / rows[0]["median_s"]
    print(json.dumps({"s3_over_file_time": round(ratio, 2)}))
    worst = max(max(r["peak_growth_mb"], r["rss_growth_mb"]) for r in rows)
    print(f"API memory growth at most {worst:.1f} MB: {'PASS' if worst < 50 else 'FAIL'} (target < 50 MB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
