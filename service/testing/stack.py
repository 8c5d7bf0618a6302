"""The service in one process for tests and benchmarks: the app over an embedded Redis (fakeredis),
optionally with worker threads running ``tiny``."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

from fastapi.testclient import TestClient

from engine.registry import quick_model
from service.domain.settings import Settings, hash_key
from service.testing.harness import Hold

KEYS = {"alice": "alice-key-123", "bob": "bob-key-456", "root": "root-key-789"}
FAST = {
    "model": quick_model(),
    "steps": 3,
    "resolution": 128,
    "texture_size": 512,
    "views": 4,
    "invert_steps": 2,
    "invert_texture_size": 128,
}


@dataclass
class Stack:
    client: TestClient
    app: object
    settings: Settings
    make_redis: object
    worker: threading.Thread | None = None
    stop: threading.Event | None = None
    workers: list = None

    @property
    def hold(self) -> Hold:
        """Holds this stack's running jobs at a known point (``MESHTEX_HOLD_FILE``)."""
        return Hold(self.settings.hold_file)

    def start_worker(
        self, wait: bool = True, queues: tuple[str, ...] | None = None, name: str | None = None
    ) -> None:
        """A worker thread (several may run; ``queues``: the RQ queues it serves, default the main one)."""
        from worker.runner import run_worker

        self.stop = self.stop or threading.Event()
        self.workers = self.workers or []
        self.worker = threading.Thread(
            target=run_worker,
            args=(self.settings, self.make_redis()),
            kwargs={"stop": self.stop, "device": "cpu", "queues": queues, "name": name},
            daemon=True,
        )
        self.worker.start()
        self.workers.append(self.worker)
        if not wait:
            return
        deadline = time.time() + 60
        while time.time() < deadline:
            if self.client.get("/readyz").status_code == 200:
                return
            time.sleep(0.1)
        raise RuntimeError("the worker did not become ready")

    def close(self) -> None:
        self.hold.off()
        if self.stop is not None:
            self.stop.set()
            for w in self.workers or [self.worker]:
                w.join(timeout=60)
        self.client.__exit__(None, None, None)


def make_stack(tmp_path, **overrides) -> Stack:
    from cli.serve import embedded_clients
    from service.api.app import create_app

    values = {
        "storage_url": f"file://{tmp_path / 'data'}",
        "api_keys": f"alice={hash_key(KEYS['alice'])},bob={hash_key(KEYS['bob'])}",
        "admin_keys": f"root={hash_key(KEYS['root'])}",
        "worker_heartbeat_s": 0.2,
        "worker_ttl_s": 2.0,
        "sse_ping_s": 0.5,
        "hold_file": str(tmp_path / "hold"),
        **overrides,
    }
    settings = Settings(**values)
    sync, aio, make = embedded_clients()
    app = create_app(settings, redis=sync, aredis=aio)
    client = TestClient(app)
    client.__enter__()
    return Stack(client, app, settings, make)


def auth(name: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {KEYS[name]}"}
