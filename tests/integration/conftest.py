"""The integration tier: a real redis-server on a free port, the API under uvicorn and workers in their
own processes, all started and stopped by these fixtures."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from service.domain.settings import hash_key

ROOT = Path(__file__).resolve().parents[2]
KEYS = {"alice": "alice-integration-key", "bob": "bob-integration-key"}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait(predicate, timeout: float, what: str) -> None:
    deadline = time.time() + timeout
    while time.time() < deadline:
        try:
            if predicate():
                return
        except Exception:
            pass
        time.sleep(0.1)
    raise RuntimeError(f"timed out waiting for {what}")


@pytest.fixture(scope="module")
def redis_url():
    binary = shutil.which("redis-server")
    if binary is None:
        if os.environ.get("CI"):
            pytest.fail("redis-server is not installed (scripts/bootstrap.sh --dev installs it)")
        pytest.skip("redis-server is not installed")
    port = free_port()
    proc = subprocess.Popen(
        [binary, "--port", str(port), "--save", "", "--appendonly", "no", "--bind", "127.0.0.1"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    import redis

    client = redis.Redis(port=port)
    _wait(client.ping, 20, "redis-server")
    yield f"redis://127.0.0.1:{port}/0"
    proc.kill()
    proc.wait(timeout=10)


@pytest.fixture(scope="module")
def env(redis_url, tmp_path_factory):
    data = tmp_path_factory.mktemp("data")
    return {
        **os.environ,
        "PYTHONPATH": str(ROOT),
        "MESHTEX_REDIS_URL": redis_url,
        "MESHTEX_STORAGE_URL": f"file://{data}",
        "MESHTEX_API_KEYS": ",".join(f"{n}={hash_key(k)}" for n, k in KEYS.items()),
        "MESHTEX_WORKER_HEARTBEAT_S": "0.5",
        "MESHTEX_WORKER_TTL_S": "3",
        "MESHTEX_REAP_STALE_S": "3",  # a killed worker's job is requeued soon
        "MESHTEX_SSE_PING_S": "1",
        "MESHTEX_DEFAULT_MODEL": "tiny",
        "MESHTEX_DEVICE": "cpu",
    }


class Proc:
    def __init__(self, args: list[str], env: dict, log: Path, cwd: Path = ROOT) -> None:
        self.args, self.env, self.log, self.cwd = args, env, log, cwd
        self.proc: subprocess.Popen | None = None

    def start(self) -> Proc:
        fh = open(self.log, "ab")  # noqa: SIM115 - the child owns it
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "service.cli.main", *self.args],
            env=self.env,
            cwd=self.cwd,
            stdout=fh,
            stderr=subprocess.STDOUT,
        )
        return self

    def kill9(self) -> None:
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(timeout=10)

    def stop(self) -> None:
        if self.proc and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()


@pytest.fixture(scope="module")
def api(env, tmp_path_factory):
    port = free_port()
    log = tmp_path_factory.mktemp("logs") / "api.log"
    proc = Proc(["serve", "--host", "127.0.0.1", "--port", str(port)], env, log).start()
    base = f"http://127.0.0.1:{port}"
    _wait(lambda: httpx.get(f"{base}/healthz").status_code == 200, 60, "the API")
    yield base
    proc.stop()


@pytest.fixture(scope="module")
def workers(env, tmp_path_factory):
    logs = tmp_path_factory.mktemp("worker-logs")
    started: list[Proc] = []

    class Workers:
        def start(self, name: str, **extra_env: str) -> Proc:
            p = Proc(
                ["worker", "--device", "cpu", "--name", name], {**env, **extra_env}, logs / f"{name}.log"
            )
            p.start()
            started.append(p)
            return p

        def stop_all(self) -> None:
            for p in started:
                p.stop()

    yield Workers()
    for p in started:
        p.stop()


def client(base: str, who: str = "alice") -> httpx.Client:
    return httpx.Client(base_url=base, headers={"Authorization": f"Bearer {KEYS[who]}"}, timeout=60)
