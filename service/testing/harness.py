"""Ports, waits and processes: one place for what every test tier and benchmark starts and polls.

Under pytest-xdist each worker (``PYTEST_XDIST_WORKER=gwN``) hands out ports from a block of its own,
below the kernel's ephemeral range, so that parallel tests never race for one port."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import httpx

from engine.registry import quick_model

ROOT = Path(__file__).resolve().parents[2]
PORT_BASE = 20_000  # below Linux's ephemeral range (32768-60999): bind(0) never hands these out
PORT_BLOCK = 500
_handed_out: set[int] = set()


def _worker_index() -> int | None:
    name = os.environ.get("PYTEST_XDIST_WORKER", "")
    return int(name[2:]) if name.startswith("gw") and name[2:].isdigit() else None


def _bindable(port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
        return True


def free_port() -> int:
    """A port on 127.0.0.1 that nothing listens on and that no other caller of this process (nor, under
    xdist, of another worker) has been given."""
    index = _worker_index()
    if index is None:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            return s.getsockname()[1]
    start = PORT_BASE + (index % 24) * PORT_BLOCK
    for port in range(start, start + PORT_BLOCK):
        if port not in _handed_out and _bindable(port):
            _handed_out.add(port)
            return port
    raise RuntimeError(f"no free port left in {start}-{start + PORT_BLOCK - 1}")


def wait_until(predicate: Callable[[], object], timeout: float, what: str, interval: float = 0.05) -> None:
    """Poll ``predicate`` until it is truthy (exceptions count as not yet); RuntimeError after ``timeout``."""
    deadline = time.monotonic() + timeout
    while True:
        with contextlib.suppress(Exception):
            if predicate():
                return
        if time.monotonic() >= deadline:
            raise RuntimeError(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(interval)


def wait_http(base: str, path: str = "/healthz", timeout: float = 60.0, status: int = 200) -> None:
    """Wait until ``GET base+path`` answers ``status`` (``/readyz``: a worker with its model is live)."""
    wait_until(lambda: httpx.get(f"{base}{path}", timeout=5).status_code == status, timeout, f"{base}{path}")


TERMINAL = ("succeeded", "failed", "canceled")


def wait_job(
    client,
    job_id: str,
    statuses: tuple[str, ...] = TERMINAL,
    *,
    stage: str | None = None,
    timeout: float = 240.0,
    headers: dict | None = None,
) -> dict:
    """The job's record once its status is one of ``statuses`` (and, with ``stage``, its progress is in
    that stage); ``client`` is an httpx or a FastAPI test client. AssertionError after ``timeout``."""
    deadline = time.monotonic() + timeout
    while True:
        job = client.get(f"/v1/jobs/{job_id}", headers=headers).json()
        if job["status"] in statuses and (stage is None or job["progress"].get("stage") == stage):
            return job
        if time.monotonic() >= deadline:
            raise AssertionError(
                f"job {job_id} stuck in {job['status']} ({job['progress'].get('stage')}): {job}"
            )
        time.sleep(0.05)


def redis_binary() -> str | None:
    return shutil.which("redis-server")


def proc_state(pid: int) -> str:
    """The kernel's state and wait channel of ``pid`` (Linux), for a message about a stuck process."""
    try:
        status = Path(f"/proc/{pid}/status").read_text().splitlines()
        wchan = Path(f"/proc/{pid}/wchan").read_text()
    except OSError as exc:
        return f"no /proc entry ({exc})"
    keep = [line for line in status if line.split(":")[0] in ("State", "VmRSS", "Threads")]
    return "; ".join(keep + [f"wchan: {wchan}"])


class Proc:
    """``python -m cli.main ARGS`` with its output in ``log``."""

    def __init__(self, args: list[str], env: dict, log: Path, cwd: Path = ROOT) -> None:
        self.args, self.env, self.log, self.cwd = args, env, log, cwd
        self.proc: subprocess.Popen | None = None

    def start(self) -> Proc:
        with open(self.log, "ab") as fh:  # the child keeps its own descriptor
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "cli.main", *self.args],
                env=self.env,
                cwd=self.cwd,
                stdout=fh,
                stderr=subprocess.STDOUT,
            )
        return self

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def kill9(self, timeout: float = 90) -> None:
        """SIGKILL, then reap. A killed process runs no more of its code, but on a loaded machine the
        kernel can take tens of seconds to tear down a large one (a model worker maps GBs)."""
        self.proc.send_signal(signal.SIGKILL)
        try:
            self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            state = proc_state(self.proc.pid)
            raise AssertionError(f"pid {self.proc.pid} outlived SIGKILL by {timeout} s: {state}") from None

    def stop(self, timeout: float = 30) -> None:
        if self.alive():
            self.proc.terminate()
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)


class RedisServer:
    """A ``redis-server`` on a free port: no persistence, or with ``aof_dir`` an append-only file that
    survives ``stop`` and ``start`` (the restart tests)."""

    def __init__(self, aof_dir: Path | None = None, port: int | None = None) -> None:
        binary = redis_binary()
        if binary is None:
            raise RuntimeError("redis-server is not installed (scripts/bootstrap.sh --dev installs it)")
        self.binary, self.aof_dir = binary, aof_dir
        self.port = port or free_port()
        self.proc: subprocess.Popen | None = None

    @property
    def url(self) -> str:
        return f"redis://127.0.0.1:{self.port}/0"

    def start(self) -> RedisServer:
        args = [self.binary, "--port", str(self.port), "--bind", "127.0.0.1", "--save", ""]
        if self.aof_dir is None:
            args += ["--appendonly", "no"]
        else:
            args += ["--dir", str(self.aof_dir), "--appendonly", "yes", "--appendfsync", "always"]
        self.proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        import redis

        client = redis.Redis(port=self.port)
        wait_until(client.ping, 20, "redis-server")
        client.close()
        return self

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            self.proc.wait(timeout=20)

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)


@contextlib.contextmanager
def redis_server(aof_dir: Path | None = None) -> Iterator[RedisServer]:
    """A started :class:`RedisServer`, killed on exit."""
    server = RedisServer(aof_dir).start()
    try:
        yield server
    finally:
        server.kill()


def service_env(redis_url: str | None, storage_url: str, **extra: str) -> dict[str, str]:
    """The environment of a service process run from this checkout, over ``tiny`` on the CPU."""
    env = {
        **os.environ,
        "PYTHONPATH": str(ROOT),
        "MESHTEX_STORAGE_URL": storage_url,
        "MESHTEX_DEFAULT_MODEL": quick_model(),
        "MESHTEX_DEVICE": "cpu",
        **extra,
    }
    if redis_url is not None:
        env["MESHTEX_REDIS_URL"] = redis_url
    return env


def start_api(
    env: dict, log: Path, *, ready_path: str = "/healthz", timeout: float = 90.0
) -> tuple[Proc, str]:
    """``meshtex serve`` on a free port, answering ``ready_path``; returns the process and its base URL."""
    port = free_port()
    proc = Proc(["serve", "--host", "127.0.0.1", "--port", str(port)], env, log).start()
    base = f"http://127.0.0.1:{port}"
    try:
        wait_http(base, ready_path, timeout)
    except RuntimeError:
        proc.stop()
        raise RuntimeError(f"the API did not answer {ready_path}; its log: {log}") from None
    return proc, base


class Hold:
    """The workers' testing hook ``MESHTEX_HOLD_FILE``: while it is on, a running job waits at its next
    cancel check in ``stage`` (several: comma-separated; any stage where empty), so that a test can act
    on a job at a known point;
    cancel, delete, shutdown and the time limit still act at once."""

    def __init__(self, path: Path | str) -> None:
        self.path = Path(path)

    def on(self, stage: str = "") -> None:
        part = self.path.with_name(self.path.name + ".part")
        part.write_text(stage)
        part.replace(self.path)  # whole: a worker never reads a half-written file

    def off(self) -> None:
        self.path.unlink(missing_ok=True)

    @contextlib.contextmanager
    def holding(self, stage: str = "") -> Iterator[Hold]:
        self.on(stage)
        try:
            yield self
        finally:
            self.off()
