"""Job service benchmarks against a real redis-server and the API under uvicorn, all on 127.0.0.1.

Subcommands (``all`` runs the five in order; each starts its own redis-server and servers on free ports
and stops them, by pid, when it is done; ``--logs DIR`` keeps the servers' logs):

- ``get``: ``GET /v1/jobs/{id}`` of one queued job under ``--concurrency`` keep-alive connections for
  ``--duration`` seconds per server (``--rounds`` interleaved rounds), against a bare FastAPI app whose
  one endpoint does one ``HGETALL meshtex:job:{id}`` on the same redis-server (``redis.asyncio`` in an
  ``async def``, and a second variant with the sync client in a ``def``). meshtex runs twice: under
  uvicorn at log level warning (as the bare app; ``cli.serve.build``, no worker) and as shipped
  (``meshtex serve``: log level info, access log on). Requests/s, p50, p99 and the throughput ratio
  (target: meshtex >= 0.7 of the bare endpoint). The load generator is a raw-asyncio HTTP/1.1 client in
  this process and shares the machine's cores with the server.
- ``submit``: ``--submits`` POST /v1/jobs of a ~1 MB GLB torus, ``--submit-concurrency`` at a time; jobs/s,
  p50, p99 (no target).
- ``sse``: ``--streams`` Server-Sent-Event streams on one queued job held ``--hold`` seconds with
  ``MESHTEX_SSE_PING_S=2``; how many opened, stayed open and got pings, the server's own
  ``meshtex_sse_streams`` gauge, Redis client count and API RSS before, during and after.
- ``upload``: API RSS growth over its idle baseline while a ``--upload-mb`` MiB body streams in
  (a GLB header over zero bytes, so validation fails fast with 422), sampled every 50 ms from
  ``/proc/PID/status`` (target: < 50 MB growth); the client streams the multipart body from a generator.
- ``breakdown``: where the GET time goes, in this process with no sockets: microseconds per call of the
  pieces (``JobStore.get``, ``queue_position``, ``to_public``, response validation) and per request
  called straight on the ASGI app for the bare app, bare variants with the threadpool dependencies and
  middleware meshtex uses, and meshtex's ``create_app``.

Usage: .venv/bin/python bench/bench_api.py all [--out result.json]
       .venv/bin/python bench/bench_api.py get [--concurrency 32] [--duration 5] [--rounds 2]
       .venv/bin/python bench/bench_api.py submit [--submits 40] [--submit-concurrency 4]
       .venv/bin/python bench/bench_api.py sse [--streams 500] [--hold 10]
       .venv/bin/python bench/bench_api.py upload [--upload-mb 200]
       .venv/bin/python bench/bench_api.py breakdown [--breakdown-n 2000]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Annotated, Any

from _common import ROOT, free_port, machine, wait_until
from fastapi import Depends, Header, Request  # module level: FastAPI resolves the string annotations here

PY = sys.executable
SCRIPT = Path(__file__).resolve()
CLK_TCK = os.sysconf("SC_CLK_TCK")
GET_TARGET_RATIO = 0.7
GET_P99_RATIO = 1.5
UPLOAD_TARGET_MB = 50.0
LOGS: dict[str, Any] = {"dir": None, "bench": ""}  # set from --logs


# --------------------------------------------------------------------------------------------------
# processes and /proc


def proc_status_kb(pid: int, field: str) -> int:
    with open(f"/proc/{pid}/status") as fh:
        for line in fh:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise KeyError(field)


def rss_mb(pid: int) -> float:
    return proc_status_kb(pid, "VmRSS") / 1024.0


def hwm_mb(pid: int) -> float:
    return proc_status_kb(pid, "VmHWM") / 1024.0


def reset_hwm(pid: int) -> bool:
    """Reset the process's peak RSS (``VmHWM``) to its current RSS; False where the kernel refuses."""
    try:
        with open(f"/proc/{pid}/clear_refs", "w") as fh:
            fh.write("5")
        return True
    except OSError:
        return False


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process (all its threads)."""
    with open(f"/proc/{pid}/stat") as fh:
        fields = fh.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


class Stack:
    """redis-server and servers started for one benchmark; stopped (by pid) on exit."""

    def __init__(self, sse_ping_s: float = 15.0) -> None:
        self.procs: list[subprocess.Popen] = []
        self.tmp = Path(tempfile.mkdtemp(prefix="meshtex-bench-api-"))
        self.storage = self.tmp / "data"
        self.sse_ping_s = sse_ping_s
        self.redis_port = free_port()
        self.redis_url = f"redis://127.0.0.1:{self.redis_port}/0"

    def __enter__(self) -> Stack:
        binary = shutil.which("redis-server") or "/usr/bin/redis-server"
        args = [binary, "--port", str(self.redis_port), "--save", "", "--appendonly", "no"]
        self._spawn([*args, "--bind", "127.0.0.1"], "redis.log")
        import redis

        client = redis.Redis(port=self.redis_port)
        wait_until(client.ping, 20, "redis-server")
        self.redis = client
        return self

    def __exit__(self, *exc) -> None:
        self._stop()
        if LOGS["dir"] is not None:
            dest = LOGS["dir"] / f"{LOGS['bench']}-{self.tmp.name}"
            dest.mkdir(parents=True, exist_ok=True)
            for log in self.tmp.glob("*.log"):
                shutil.copy(log, dest / log.name)
        shutil.rmtree(self.tmp, ignore_errors=True)

    def _stop(self) -> None:
        for p in reversed(self.procs):
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(timeout=10)

    def _spawn(self, args: list[str], log: str, env: dict | None = None) -> subprocess.Popen:
        fh = open(self.tmp / log, "ab")  # noqa: SIM115 - the child owns it
        proc = subprocess.Popen(args, env=env, cwd=ROOT, stdout=fh, stderr=subprocess.STDOUT)
        self.procs.append(proc)
        return proc

    def env(self) -> dict[str, str]:
        return {
            **os.environ,
            "PYTHONPATH": str(ROOT),
            "MESHTEX_REDIS_URL": self.redis_url,
            "MESHTEX_STORAGE_URL": f"file://{self.storage}",
            "MESHTEX_ALLOW_INSECURE": "1",
            "MESHTEX_RATE_LIMIT_PER_MINUTE": "1000000",
            "MESHTEX_MAX_ACTIVE_JOBS_PER_KEY": "1000000",
            "MESHTEX_MAX_UPLOAD_BYTES": "300000000",
            "MESHTEX_SSE_PING_S": str(self.sse_ping_s),
            # one anonymous caller opens every stream: capacity, not the per-key cap, is measured
            "MESHTEX_MAX_EVENT_STREAMS_PER_KEY": "1000",
        }

    def server(self, kind: str) -> tuple[subprocess.Popen, int]:
        """``cli`` (``meshtex serve`` as shipped), ``warning`` (meshtex at log level warning),
        ``bare-async`` or ``bare-sync``; waits until it answers."""
        port = free_port()
        if kind == "cli":
            args = [PY, "-m", "cli.main", "serve", "--host", "127.0.0.1", "--port", str(port)]
        elif kind == "warning":
            args = [PY, str(SCRIPT), "_serve-meshtex", "--port", str(port)]
        elif kind in ("bare-async", "bare-sync"):
            mode = kind.split("-")[1]
            args = [PY, str(SCRIPT), "_serve-bare", "--port", str(port), "--mode", mode]
            args += ["--redis-url", self.redis_url]
        else:
            raise ValueError(kind)
        proc = self._spawn(args, f"{kind}.log", self.env())
        probe = "/v1/jobs/00000000-0000-0000-0000-000000000000"
        import httpx

        def up() -> bool:
            if proc.poll() is not None:
                raise RuntimeError(f"{kind} server exited; see {self.tmp / (kind + '.log')}")
            return httpx.get(f"http://127.0.0.1:{port}{probe}", timeout=2).status_code in (200, 404)

        deadline = time.time() + 90
        while True:
            try:
                if up():
                    break
            except RuntimeError:
                raise
            except Exception:
                pass
            if time.time() > deadline:
                raise RuntimeError(f"timed out waiting for the {kind} server")
            time.sleep(0.1)
        return proc, port


# --------------------------------------------------------------------------------------------------
# the servers run in child processes


def serve_meshtex(port: int) -> None:
    """The meshtex API with no worker, under uvicorn at log level warning (``meshtex serve`` uses info)."""
    import logging

    import uvicorn

    from cli.serve import build
    from service.domain.settings import Settings

    logging.basicConfig(level=logging.WARNING)
    app, _, _ = build(Settings(), start_worker=False)
    uvicorn.run(app, host="127.0.0.1", port=port, log_level="warning")


def _dep_client(request: Request) -> Any:
    return request.app.state.client


def _dep_who(
    authorization: Annotated[str | None, Header()] = None,
    x_api_key: Annotated[str | None, Header()] = None,
) -> str:
    return x_api_key or authorization or "anonymous"


def build_bare_app(redis_url: str, mode: str, middleware: bool = False, deps: bool = False):
    """A bare FastAPI app: one endpoint, one HGETALL of the job hash, the fields as JSON. ``middleware``
    adds one no-op ``@app.middleware("http")`` (the kind ``service.api.metrics.install`` adds); ``deps``
    (sync mode only) gives the endpoint two plain ``def`` dependencies, one reading two headers (the
    shape of meshtex's ``get_store`` and ``get_principal``)."""
    import redis
    import redis.asyncio
    from fastapi import FastAPI
    from fastapi.responses import JSONResponse

    app = FastAPI()

    def body(raw: dict) -> Any:
        if not raw:
            return JSONResponse({"detail": "not found"}, status_code=404)
        return {k.decode(): v.decode() for k, v in raw.items()}

    if mode == "async":
        aclient = redis.asyncio.Redis.from_url(redis_url)

        @app.get("/v1/jobs/{job_id}")
        async def get_job_async(job_id: str) -> Any:
            return body(await aclient.hgetall(f"meshtex:job:{job_id}"))

    elif not deps:
        client = redis.Redis.from_url(redis_url)

        @app.get("/v1/jobs/{job_id}")
        def get_job_sync(job_id: str) -> Any:
            return body(client.hgetall(f"meshtex:job:{job_id}"))

    else:
        app.state.client = redis.Redis.from_url(redis_url)

        @app.get("/v1/jobs/{job_id}")
        def get_job_deps(
            job_id: str,
            c: Annotated[Any, Depends(_dep_client)],
            who: Annotated[str, Depends(_dep_who)],
        ) -> Any:
            return body(c.hgetall(f"meshtex:job:{job_id}"))

    if middleware:

        @app.middleware("http")
        async def _noop(request: Request, call_next):
            return await call_next(request)

    return app


def serve_bare(port: int, redis_url: str, mode: str) -> None:
    import uvicorn

    uvicorn.run(build_bare_app(redis_url, mode), host="127.0.0.1", port=port, log_level="warning")


# --------------------------------------------------------------------------------------------------
# helpers


def pct(values: list[float], q: float) -> float:
    """Nearest-rank percentile (q in 0..100)."""
    if not values:
        return float("nan")
    s = sorted(values)
    k = max(0, min(len(s) - 1, int(round(q / 100.0 * len(s) + 0.5)) - 1))
    return s[k]


def ms(x: float) -> float:
    return round(1000.0 * x, 2)


def torus_glb(segments: int, rings: int, texture_size: int) -> bytes:
    from engine.io.glb import mesh_glb_bytes
    from engine.io.samples import torus

    m = torus(segments=segments, rings=rings, texture_size=texture_size)
    return mesh_glb_bytes(m, m.materials[0].image[..., :3])


def submit(base: str, data: bytes, name: str = "torus.glb") -> dict:
    import httpx

    r = httpx.post(
        f"{base}/v1/jobs",
        files={"file": (name, data, "model/gltf-binary")},
        data={"params": json.dumps({"prompt": "x", "model": "tiny"})},
        timeout=120,
    )
    if r.status_code != 202:
        raise RuntimeError(f"submit answered {r.status_code}: {r.text[:300]}")
    return r.json()


def _content_length(head: bytes) -> int:
    low = head.lower()
    i = low.find(b"\r\ncontent-length:")
    if i < 0:
        raise RuntimeError(f"no Content-Length in {head[:200]!r}")
    j = low.find(b"\r\n", i + 2)
    return int(low[i + 17 : j])


# --------------------------------------------------------------------------------------------------
# 1. GET /v1/jobs/{id}


async def _get_load(port: int, path: str, concurrency: int, duration: float, warmup: float) -> dict:
    req = f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nAccept: application/json\r\n\r\n".encode()
    lat: list[float] = []
    done_in_window = 0
    statuses: Counter = Counter()
    errors: Counter = Counter()
    t_start = time.perf_counter()
    t_measure = t_start + warmup
    t_end = t_measure + duration

    async def client() -> None:
        nonlocal done_in_window
        try:
            reader, writer = await asyncio.open_connection("127.0.0.1", port)
        except OSError as exc:
            errors[type(exc).__name__] += 1
            return
        try:
            while True:
                t0 = time.perf_counter()
                if t0 >= t_end:
                    break
                writer.write(req)
                head = await reader.readuntil(b"\r\n\r\n")
                await reader.readexactly(_content_length(head))
                t1 = time.perf_counter()
                if t0 >= t_measure:
                    lat.append(t1 - t0)
                    statuses[int(head[9:12])] += 1
                if t_measure <= t1 < t_end:
                    done_in_window += 1
        except (OSError, asyncio.IncompleteReadError, RuntimeError) as exc:
            errors[type(exc).__name__] += 1
        finally:
            writer.close()

    await asyncio.gather(*(client() for _ in range(concurrency)))
    return {
        "completed": done_in_window,
        "duration_s": duration,
        "latencies": lat,
        "statuses": dict(statuses),
        "errors": dict(errors),
    }


def bench_get(args) -> dict:
    targets = ["bare-async", "bare-sync", "warning", "cli"]
    labels = {
        "bare-async": "bare FastAPI, async def + redis.asyncio HGETALL",
        "bare-sync": "bare FastAPI, def + sync redis HGETALL",
        "warning": "meshtex API, uvicorn log level warning",
        "cli": "meshtex API as shipped (`meshtex serve`, log level info)",
    }
    with Stack() as st:
        servers = {t: st.server(t) for t in targets}
        base = f"http://127.0.0.1:{servers['cli'][1]}"
        job = submit(base, torus_glb(64, 32, 64))
        path = f"/v1/jobs/{job['id']}"
        import httpx

        for t, (_proc, port) in servers.items():  # each answers 200 with the record
            r = httpx.get(f"http://127.0.0.1:{port}{path}", timeout=10)
            assert r.status_code == 200 and r.json()["id"] == job["id"], (t, r.status_code, r.text[:200])
        acc: dict[str, dict] = {
            t: {"completed": 0, "duration_s": 0.0, "lat": [], "rps_rounds": [], "statuses": Counter()}
            for t in targets
        }
        for t in targets:
            acc[t].update(errors=Counter(), server_cpu_s=0.0, client_cpu_s=0.0)
        for _ in range(args.rounds):
            for t in targets:
                proc, port = servers[t]
                c0, p0 = cpu_s(proc.pid), time.process_time()
                res = asyncio.run(_get_load(port, path, args.concurrency, args.duration, args.warmup))
                c1, p1 = cpu_s(proc.pid), time.process_time()
                a = acc[t]
                a["completed"] += res["completed"]
                a["duration_s"] += res["duration_s"]
                a["lat"] += res["latencies"]
                a["rps_rounds"].append(round(res["completed"] / res["duration_s"], 1))
                a["statuses"].update(res["statuses"])
                a["errors"].update(res["errors"])
                # CPU includes the warm-up second; as a share of wall time over warm-up + window
                a["server_cpu_s"] += c1 - c0
                a["client_cpu_s"] += p1 - p0
        rows = []
        for t in targets:
            a = acc[t]
            wall = a["duration_s"] + args.rounds * args.warmup
            rows.append(
                {
                    "case": labels[t],
                    "server": t,
                    "requests_per_s": round(a["completed"] / a["duration_s"], 1),
                    "rps_per_round": a["rps_rounds"],
                    "p50_ms": ms(pct(a["lat"], 50)),
                    "p99_ms": ms(pct(a["lat"], 99)),
                    "max_ms": ms(max(a["lat"])) if a["lat"] else None,
                    "requests": len(a["lat"]),
                    "statuses": dict(a["statuses"]),
                    "errors": dict(a["errors"]),
                    "server_cpu_pct_of_one_core": round(100 * a["server_cpu_s"] / wall, 1),
                    "loadgen_cpu_pct_of_one_core": round(100 * a["client_cpu_s"] / wall, 1),
                }
            )
        by = {r["server"]: r for r in rows}
        ratios = {
            f"{m}/{b}": round(by[m]["requests_per_s"] / by[b]["requests_per_s"], 3)
            for m in ("warning", "cli")
            for b in ("bare-async", "bare-sync")
        }
        primary = ratios["warning/bare-async"]
        p99_ratio = round(by["warning"]["p99_ms"] / by["bare-async"]["p99_ms"], 3)
        return {
            "benchmark": "get",
            "concurrency": args.concurrency,
            "duration_s_per_round": args.duration,
            "warmup_s_per_round": args.warmup,
            "rounds": args.rounds,
            "job_status": job["status"],
            "rows": rows,
            "ratios": ratios,
            "p99_ratio_warning/bare-async": p99_ratio,
            "target": f"meshtex >= {GET_TARGET_RATIO} x bare throughput and p99 <= {GET_P99_RATIO} x bare's "
            "(meshtex warning / bare-async)",
            "verdict": "pass" if primary >= GET_TARGET_RATIO and p99_ratio <= GET_P99_RATIO else "FAIL",
        }


# --------------------------------------------------------------------------------------------------
# 2. submit


async def _submit_load(base: str, data: bytes, n: int, concurrency: int) -> dict:
    import httpx

    lat: list[float] = []
    statuses: Counter = Counter()
    params = json.dumps({"prompt": "x", "model": "tiny"})
    todo = list(range(n))
    async with httpx.AsyncClient(base_url=base, timeout=120) as c:

        async def worker() -> None:
            while todo:
                todo.pop()
                t0 = time.perf_counter()
                r = await c.post(
                    "/v1/jobs",
                    files={"file": ("torus.glb", data, "model/gltf-binary")},
                    data={"params": params},
                )
                lat.append(time.perf_counter() - t0)
                statuses[r.status_code] += 1

        t0 = time.perf_counter()
        await asyncio.gather(*(worker() for _ in range(concurrency)))
        wall = time.perf_counter() - t0
    return {"wall_s": wall, "lat": lat, "statuses": dict(statuses)}


def bench_submit(args) -> dict:
    data = torus_glb(192, 112, 256)
    with Stack() as st:
        proc, port = st.server("cli")
        base = f"http://127.0.0.1:{port}"
        t0 = time.perf_counter()
        submit(base, data)  # the first one imports trimesh and the engine's mesh code
        cold = time.perf_counter() - t0
        submit(base, data)
        c0 = cpu_s(proc.pid)
        res = asyncio.run(_submit_load(base, data, args.submits, args.submit_concurrency))
        server_cpu = cpu_s(proc.pid) - c0
        from rq import Queue

        queued = Queue("meshtex", connection=st.redis).count
    return {
        "benchmark": "submit",
        "file_bytes": len(data),
        "faces": 2 * 192 * 112,
        "submits": args.submits,
        "concurrency": args.submit_concurrency,
        "cold_first_submit_ms": ms(cold),
        "wall_s": round(res["wall_s"], 3),
        "jobs_per_s": round(args.submits / res["wall_s"], 2),
        "p50_ms": ms(pct(res["lat"], 50)),
        "p99_ms": ms(pct(res["lat"], 99)),
        "max_ms": ms(max(res["lat"])),
        "statuses": res["statuses"],
        "rq_queue_length_after": queued,
        "server_cpu_pct_of_one_core": round(100 * server_cpu / res["wall_s"], 1),
    }


# --------------------------------------------------------------------------------------------------
# 3. SSE streams


class _Stream:
    __slots__ = ("data", "eof_at", "error", "ping_times", "status", "writer")

    def __init__(self) -> None:
        self.status = 0
        self.data = bytearray()
        self.ping_times: list[float] = []
        self.eof_at: float | None = None
        self.error: str | None = None
        self.writer = None


def _gauge(text: str, name: str) -> float | None:
    for line in text.splitlines():
        if line.startswith(name + " "):
            return float(line.split()[1])
    return None


async def _sse(args, st: Stack, pid: int, port: int, job_id: str) -> dict:
    import httpx

    path = f"/v1/jobs/{job_id}/events"
    req = f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nAccept: text/event-stream\r\n\r\n".encode()
    streams = [_Stream() for _ in range(args.streams)]
    sem = asyncio.Semaphore(64)
    readers: list[asyncio.Task] = []

    async def read_loop(s: _Stream, reader: asyncio.StreamReader) -> None:
        try:
            while True:
                chunk = await reader.read(65536)
                if not chunk:
                    s.eof_at = time.perf_counter()
                    return
                before = s.data.count(b": ping")
                s.data += chunk
                s.ping_times += [time.perf_counter()] * (s.data.count(b": ping") - before)
        except (OSError, asyncio.CancelledError) as exc:
            if not isinstance(exc, asyncio.CancelledError):
                s.error = type(exc).__name__
                s.eof_at = time.perf_counter()

    async def open_one(s: _Stream) -> None:
        async with sem:
            try:
                reader, writer = await asyncio.wait_for(asyncio.open_connection("127.0.0.1", port), 30)
                s.writer = writer
                writer.write(req)
                head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), 30)
                s.status = int(head[9:12])
            except (OSError, TimeoutError, asyncio.IncompleteReadError) as exc:
                s.error = type(exc).__name__
                return
        readers.append(asyncio.create_task(read_loop(s, reader)))

    async with httpx.AsyncClient(base_url=f"http://127.0.0.1:{port}", timeout=30) as c:
        rss_before = rss_mb(pid)
        reset_hwm(pid)
        clients_before = int(st.redis.info("clients")["connected_clients"])
        t_open = time.perf_counter()
        await asyncio.gather(*(open_one(s) for s in streams))
        t_opened = time.perf_counter()
        opened = sum(1 for s in streams if s.status == 200)
        # hold; sample once in the middle
        await asyncio.sleep(args.hold / 2)
        metrics = (await c.get("/metrics")).text
        gauge_mid = _gauge(metrics, "meshtex_sse_streams")
        clients_mid = int(st.redis.info("clients")["connected_clients"])
        rss_mid = rss_mb(pid)
        get_lat = []
        for _ in range(20):
            t0 = time.perf_counter()
            r = await c.get(f"/v1/jobs/{job_id}")
            get_lat.append(time.perf_counter() - t0)
            assert r.status_code == 200
        await asyncio.sleep(max(0.0, args.hold - (time.perf_counter() - t_opened)))
        t_hold_end = time.perf_counter()
        rss_end_hold = rss_mb(pid)
        peak_hold = hwm_mb(pid)
        ok_open = [s for s in streams if s.status == 200 and s.eof_at is None and s.error is None]
        in_hold = [sum(1 for t in s.ping_times if t_opened <= t <= t_hold_end) for s in streams]
        for s in streams:
            if s.writer is not None:
                s.writer.close()
        for t in readers:
            t.cancel()
        await asyncio.gather(*readers, return_exceptions=True)
        await asyncio.sleep(3.0)
        gauge_after = _gauge((await c.get("/metrics")).text, "meshtex_sse_streams")
        clients_after = int(st.redis.info("clients")["connected_clients"])
        rss_after = rss_mb(pid)
    expected = int(args.hold // args.ping) - 1
    ok_ids = {id(s) for s in ok_open}
    ok_pings = [p for s, p in zip(streams, in_hold) if id(s) in ok_ids]
    errors = Counter(s.error for s in streams if s.error)
    all_ok = len(ok_open) == args.streams and min(ok_pings or [0]) >= max(1, expected)
    return {
        "benchmark": "sse",
        "streams": args.streams,
        "ping_s": args.ping,
        "hold_s": round(t_hold_end - t_opened, 2),
        "open_all_s": round(t_opened - t_open, 2),
        "opened_200": opened,
        "open_through_hold": len(ok_open),
        "closed_early_or_failed": args.streams - len(ok_open),
        "errors": dict(errors),
        "pings_per_stream_in_hold": {
            "min": min(ok_pings) if ok_pings else 0,
            "median": statistics.median(ok_pings) if ok_pings else 0,
            "max": max(ok_pings) if ok_pings else 0,
            "expected_at_least": max(1, expected),
        },
        "streams_with_a_status_event": sum(1 for s in streams if b"event: status" in s.data),
        "server_gauge_mid": gauge_mid,
        "server_gauge_after_close": gauge_after,
        "redis_clients": {"before": clients_before, "mid": clients_mid, "after_close": clients_after},
        "api_rss_mb": {
            "before": round(rss_before, 1),
            "mid_hold": round(rss_mid, 1),
            "end_hold": round(rss_end_hold, 1),
            "peak_hold_vmhwm": round(peak_hold, 1),
            "after_close_3s": round(rss_after, 1),
        },
        "get_during_hold_ms": {"p50": ms(pct(get_lat, 50)), "max": ms(max(get_lat))},
        "verdict": "pass" if all_ok else "FAIL",
    }


def bench_sse(args) -> dict:
    with Stack(sse_ping_s=args.ping) as st:
        proc, port = st.server("cli")
        job = submit(f"http://127.0.0.1:{port}", torus_glb(64, 32, 64))
        time.sleep(1.0)
        return asyncio.run(_sse(args, st, proc.pid, port, job["id"]))


# --------------------------------------------------------------------------------------------------
# 4. a large upload


def make_big_glb(path: Path, size: int) -> None:
    """``size`` bytes: a GLB header whose JSON chunk is not JSON, then zeros (sniffs as GLB, fails to parse
    at once)."""
    junk = b"{not a gltf json}"
    head = b"glTF" + (2).to_bytes(4, "little") + size.to_bytes(4, "little")
    head += len(junk).to_bytes(4, "little") + b"JSON" + junk
    with open(path, "wb") as fh:
        fh.write(head)
        fh.truncate(size)


def bench_upload(args) -> dict:
    import httpx

    size = args.upload_mb * 1024 * 1024
    with Stack() as st:
        proc, port = st.server("cli")
        pid = proc.pid
        base = f"http://127.0.0.1:{port}"
        submit(base, torus_glb(64, 32, 64))  # warm: the engine's mesh code is imported
        big = st.tmp / "big.glb"
        make_big_glb(big, size)
        boundary = "meshtexbench7f3a9c1e"
        pre = (
            f'--{boundary}\r\nContent-Disposition: form-data; name="params"\r\n\r\n'
            + json.dumps({"prompt": "x", "model": "tiny"})
            + f'\r\n--{boundary}\r\nContent-Disposition: form-data; name="file"; filename="big.glb"\r\n'
            "Content-Type: model/gltf-binary\r\n\r\n"
        ).encode()
        post = f"\r\n--{boundary}--\r\n".encode()
        length = len(pre) + size + len(post)
        marks: dict[str, float] = {}

        def body():
            yield pre
            with open(big, "rb") as fh:
                while chunk := fh.read(1 << 20):
                    yield chunk
            marks["client_sent"] = time.perf_counter()
            yield post

        time.sleep(1.0)
        idle = []
        for _ in range(20):
            idle.append(rss_mb(pid))
            time.sleep(0.05)
        baseline = statistics.median(idle)
        hwm_ok = reset_hwm(pid)
        reset_hwm(os.getpid())
        client_rss0 = rss_mb(os.getpid())
        samples: list[tuple[float, float]] = []
        stop = threading.Event()
        stored_at: dict[str, float] = {}

        def sampler() -> None:
            jobs = st.storage / "jobs"
            while not stop.is_set():
                samples.append((time.perf_counter(), rss_mb(pid)))
                if "t" not in stored_at and any(jobs.glob("*/input/big.glb")):
                    stored_at["t"] = time.perf_counter()
                    stored_at["hwm"] = hwm_mb(pid)
                time.sleep(0.05)

        th = threading.Thread(target=sampler, daemon=True)
        t0 = time.perf_counter()
        th.start()
        r = httpx.post(
            f"{base}/v1/jobs",
            content=body(),
            headers={
                "Content-Type": f"multipart/form-data; boundary={boundary}",
                "Content-Length": str(length),
            },
            timeout=600,
        )
        t_done = time.perf_counter()
        hwm_whole = hwm_mb(pid)
        time.sleep(0.2)
        stop.set()
        th.join()
        client_peak = hwm_mb(os.getpid())
        t_stored = stored_at.get("t", t_done)
        streaming = [m for t, m in samples if t <= t_stored]
        whole = [m for _, m in samples]
        try:
            answer = r.json()
        except ValueError:
            answer = {"text": r.text[:200]}
        peak_stream = max(streaming) if streaming else float("nan")
        growth = peak_stream - baseline
        return {
            "benchmark": "upload",
            "body_bytes": length,
            "file_bytes": size,
            "status": r.status_code,
            "code": answer.get("code") or answer.get("title"),
            "detail": str(answer.get("detail", ""))[:160],
            # the stored file is seen only if it outlives one 50 ms sample; else stream_s = response_s
            "stored_file_seen": "t" in stored_at,
            "stream_s": round(t_stored - t0, 2),
            "client_sent_s": round(marks.get("client_sent", t_done) - t0, 2),
            "response_s": round(t_done - t0, 2),
            "upload_mb_per_s": round(size / 1e6 / max(1e-9, t_stored - t0), 1),
            "rss_samples_streaming": len(streaming),
            "api_rss_mb": {
                "idle_baseline": round(baseline, 1),
                "peak_while_streaming": round(peak_stream, 1),
                "peak_growth_while_streaming": round(growth, 1),
                "vmhwm_at_stored": round(stored_at["hwm"], 1) if "hwm" in stored_at else None,
                "vmhwm_reset": hwm_ok,
                "peak_whole_request": round(max(whole), 1),
                "vmhwm_whole_request": round(hwm_whole, 1) if hwm_ok else None,
                "after": round(rss_mb(pid), 1),
            },
            "client_rss_mb": {"start": round(client_rss0, 1), "peak": round(client_peak, 1)},
            "target": f"growth < {UPLOAD_TARGET_MB} MB while streaming",
            "verdict": "pass" if growth < UPLOAD_TARGET_MB else "FAIL",
        }


# --------------------------------------------------------------------------------------------------
# 5. where the GET time goes (in-process, no sockets)


async def _asgi_get(app, path: str, n: int) -> float:
    """Mean seconds per ``GET path`` called straight on the ASGI app, one at a time (no HTTP parsing)."""
    never = asyncio.Event()
    scope = {
        "type": "http",
        "asgi": {"version": "3.0"},
        "http_version": "1.1",
        "method": "GET",
        "scheme": "http",
        "path": path,
        "raw_path": path.encode(),
        "query_string": b"",
        "root_path": "",
        "headers": [(b"host", b"127.0.0.1"), (b"accept", b"application/json")],
        "client": ("127.0.0.1", 50000),
        "server": ("127.0.0.1", 8000),
    }
    status = {}

    async def one() -> None:
        sent = {"body": False}

        async def receive():
            if not sent["body"]:
                sent["body"] = True
                return {"type": "http.request", "body": b"", "more_body": False}
            await never.wait()
            return {"type": "http.disconnect"}

        async def send(message):
            if message["type"] == "http.response.start":
                status["last"] = message["status"]

        await app({**scope, "state": {}}, receive, send)

    for _ in range(max(1, n // 10)):
        await one()
    t0 = time.perf_counter()
    for _ in range(n):
        await one()
    dt = (time.perf_counter() - t0) / n
    if status.get("last") != 200:
        raise RuntimeError(f"{path} answered {status}")
    return dt


def _per_call(fn, n: int) -> float:
    for _ in range(max(1, n // 10)):
        fn()
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t0) / n


def bench_breakdown(args) -> dict:
    """Microseconds per piece of ``GET /v1/jobs/{id}``, one call at a time in this process."""
    import logging
    from types import SimpleNamespace

    from service.api.app import create_app
    from service.api.deps import to_public
    from service.domain.queue import enqueue, queue_position
    from service.domain.settings import Settings
    from service.domain.store import JobStore, new_job_id, now

    logging.getLogger("meshtex").setLevel(logging.ERROR)
    n = args.breakdown_n
    with Stack() as st:
        settings = Settings(redis_url=st.redis_url, storage_url=f"file://{st.storage}", allow_insecure=True)
        import redis

        r = redis.Redis.from_url(st.redis_url)
        store = JobStore(r)
        job_id = new_job_id()
        rec = {
            "id": job_id,
            "kind": "texture",
            "owner": "anonymous",
            "status": "queued",
            "created_at": now(),
            "params": {"prompt": "x", "model": "tiny"},
            "input_name": "torus.glb",
            "input_key": f"jobs/{job_id}/input/torus.glb",
            "progress": {"stage": "queued"},
            "attempts": 0,
            "webhook_events": ["terminal"],
            "fingerprint": "0" * 64,
        }
        store.create(rec)
        store.update(job_id, rq_id=enqueue(r, settings.queue_name, job_id))
        full = store.get(job_id)
        fake = SimpleNamespace(app=SimpleNamespace(state=SimpleNamespace(settings=settings, redis=r)))
        key = store.k_job(job_id)
        body = to_public(full, fake)
        pieces = {
            "redis HGETALL (sync client)": _per_call(lambda: r.hgetall(key), n),
            "JobStore.get": _per_call(lambda: store.get(job_id), n),
            "queue_position (RQ Queue + LPOS)": _per_call(
                lambda: queue_position(r, settings.queue_name, full["rq_id"]), n
            ),
            "to_public without queue_position": _per_call(lambda: to_public(full), n),
            "to_public with queue_position": _per_call(lambda: to_public(full, fake), n),
            "JobPublic dump + re-validate + JSON": _per_call(
                lambda: json.dumps(
                    type(body).model_validate(body.model_dump()).model_dump(mode="json")
                ).encode(),
                n,
            ),
        }
        path = f"/v1/jobs/{job_id}"
        apps = {
            "bare async def + redis.asyncio": build_bare_app(st.redis_url, "async"),
            "bare def + sync redis (threadpool)": build_bare_app(st.redis_url, "sync"),
            "bare async + one no-op http middleware": build_bare_app(st.redis_url, "async", True),
            "bare def + two def dependencies (threadpool x3)": build_bare_app(
                st.redis_url, "sync", deps=True
            ),
            "the same + one no-op http middleware": build_bare_app(st.redis_url, "sync", True, True),
            "meshtex create_app": create_app(settings),
        }

        async def run_apps() -> dict:
            return {name: await _asgi_get(app, path, n) for name, app in apps.items()}

        asgi = asyncio.run(run_apps())
    return {
        "benchmark": "breakdown",
        "calls_each": n,
        "pieces_us": {k: round(v * 1e6, 1) for k, v in pieces.items()},
        "asgi_us_per_request": {k: round(v * 1e6, 1) for k, v in asgi.items()},
    }


# --------------------------------------------------------------------------------------------------


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    commands = ["all", "get", "submit", "sse", "upload", "breakdown", "_serve-meshtex", "_serve-bare"]
    ap.add_argument("what", choices=commands)
    ap.add_argument("--concurrency", type=int, default=32)
    ap.add_argument("--duration", type=float, default=5.0, help="measured seconds per server per round")
    ap.add_argument("--warmup", type=float, default=1.0, help="unmeasured seconds before each window")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--submits", type=int, default=40)
    ap.add_argument("--submit-concurrency", type=int, default=4)
    ap.add_argument("--streams", type=int, default=500)
    ap.add_argument("--hold", type=float, default=10.0)
    ap.add_argument("--ping", type=float, default=2.0, help="MESHTEX_SSE_PING_S for the sse benchmark")
    ap.add_argument("--upload-mb", type=int, default=200, help="MiB")
    ap.add_argument("--breakdown-n", type=int, default=2000, help="calls per piece for breakdown")
    ap.add_argument("--logs", type=Path, help="copy the servers' logs into this folder")
    ap.add_argument("--out", type=Path, help="also write the JSON here")
    ap.add_argument("--port", type=int)
    ap.add_argument("--redis-url")
    ap.add_argument("--mode", choices=["async", "sync"], default="async")
    args = ap.parse_args()
    if args.what == "_serve-meshtex":
        serve_meshtex(args.port)
        return
    if args.what == "_serve-bare":
        serve_bare(args.port, args.redis_url, args.mode)
        return

    runs = {
        "get": bench_get,
        "submit": bench_submit,
        "sse": bench_sse,
        "upload": bench_upload,
        "breakdown": bench_breakdown,
    }
    chosen = list(runs) if args.what == "all" else [args.what]
    results = []
    t0 = time.perf_counter()
    LOGS["dir"] = args.logs
    for name in chosen:
        LOGS["bench"] = name
        t = time.perf_counter()
        res = runs[name](args)
        res["bench_wall_s"] = round(time.perf_counter() - t, 1)
        print(json.dumps(res), flush=True)
        results.append(res)
    doc = {
        "benchmark": "bench_api",
        "machine": machine(),
        "wall_s": round(time.perf_counter() - t0, 1),
        "results": results,
    }
    text = json.dumps(doc, indent=2)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
