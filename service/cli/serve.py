"""``meshtex serve``: the API under uvicorn; embedded (no Redis URL) it also runs one worker thread over
an in-process fake Redis, so one command on a fresh machine takes a mesh in and gives a GLB back."""

from __future__ import annotations

import logging
import threading

from service.domain.settings import Settings

log = logging.getLogger("meshtex")


def embedded_clients():
    """A shared in-process fake Redis: a sync client, an asyncio client, and a factory for more."""
    import fakeredis

    server = fakeredis.FakeServer()

    def make():
        return fakeredis.FakeStrictRedis(server=server)

    return make(), fakeredis.FakeAsyncRedis(server=server), make


def build(settings: Settings, *, start_worker: bool = True, device: str | None = None):
    """The app and, embedded, the worker thread and its stop event."""
    from service.api.app import create_app

    if not settings.embedded:
        return create_app(settings), None, None
    sync, aio, make = embedded_clients()
    app = create_app(settings, redis=sync, aredis=aio)
    if not start_worker:
        return app, None, None
    from worker.runner import run_worker

    stop = threading.Event()
    thread = threading.Thread(
        target=run_worker,
        args=(settings, make()),
        kwargs={"stop": stop, "device": device},
        name="meshtex-worker",
        daemon=True,
    )
    thread.start()
    return app, thread, stop


def serve(
    settings: Settings,
    host: str = "127.0.0.1",
    port: int = 8000,
    device: str | None = None,
    access_log: bool = False,
) -> None:
    import uvicorn

    if (
        host not in ("127.0.0.1", "localhost", "::1")
        and not settings.auth_enabled
        and not settings.allow_insecure
    ):
        raise ValueError(
            f"meshtex serve --host {host} without API keys would let anyone on the network submit jobs: "
            "set MESHTEX_API_KEYS, or MESHTEX_ALLOW_INSECURE=1 to run an open server on purpose"
        )
    app, thread, stop = build(settings, device=device)
    log.warning(
        "meshtex API on http://%s:%d (%s)",
        host,
        port,
        "embedded" if settings.embedded else settings.redis_url,
    )
    try:
        uvicorn.run(app, host=host, port=port, log_level="info", access_log=access_log)
    finally:
        if stop is not None:
            stop.set()
            thread.join(timeout=30)
