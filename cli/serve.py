"""``meshtex serve``: the API under uvicorn; embedded (no Redis URL) it also runs two worker threads over
an in-process fake Redis, so one command on a fresh machine takes a mesh in and gives a GLB back: one
prepares texture jobs (load, validate, UVs) while the other runs the model on the job before."""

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


class Threads:
    """The embedded worker threads: ``join`` waits for all of them, then saves the embedded state one
    last time (``keeper``)."""

    def __init__(self, threads: list[threading.Thread], keeper=None) -> None:
        self.threads, self.keeper = threads, keeper

    def join(self, timeout: float | None = None) -> None:
        for t in self.threads:
            t.join(timeout)
        if self.keeper is not None:
            self.keeper.stop()

    def is_alive(self) -> bool:
        return any(t.is_alive() for t in self.threads)


def embedded_settings(settings: Settings) -> Settings:
    """Embedded, texture jobs prepare on their own thread and queue (``<queue>-prep``) unless
    ``MESHTEX_PREP_QUEUE_NAME`` names another."""
    return settings.model_copy(
        update={"prep_queue_name": settings.prep_queue_name or f"{settings.queue_name}-prep"}
    )


def build(settings: Settings, *, start_worker: bool = True, device: str | None = None):
    """The app and, embedded, the worker threads (one preparing, one running the model) and their stop
    event."""
    from service.api.app import create_app

    if not settings.embedded:
        return create_app(settings), None, None
    settings = embedded_settings(settings)
    sync, aio, make = embedded_clients()
    keeper = keep_state(settings, sync)
    app = create_app(settings, redis=sync, aredis=aio)
    if not start_worker:
        return app, Threads([], keeper), None
    from worker.runner import run_worker

    stop = threading.Event()
    threads = []
    for name, queue, preload in (
        ("meshtex-prep", settings.prep_queue_name, False),
        ("meshtex-worker", settings.queue_name, True),
    ):
        thread = threading.Thread(
            target=run_worker,
            args=(settings, make()),
            kwargs={"stop": stop, "device": device, "queues": (queue,), "preload": preload},
            name=name,
            daemon=True,
        )
        thread.start()
        threads.append(thread)
    return app, Threads(threads, keeper), stop


def keep_state(settings: Settings, redis):
    """With ``MESHTEX_EMBEDDED_STATE`` (on by default) and a file:// store, the fake Redis is read
    back from ``<data>/.embedded/redis.json`` and saved there every ``MESHTEX_EMBEDDED_STATE_S``
    seconds and at shutdown, so the jobs outlive a restart. Returns the keeper, or None."""
    if not settings.embedded_state or not settings.storage_url.startswith("file://"):
        return None
    from cli.embedded_state import Keeper, restore

    path = settings.storage_root / ".embedded" / "redis.json"
    restore(redis, path)
    return Keeper(redis, path, settings.embedded_state_s).start()


def header_deadline_protocol(timeout_s: float) -> type:
    """uvicorn's h11 protocol with a deadline on each request's headers: a connection that has not
    sent a whole request head ``timeout_s`` after it opened (or after its last response) is closed.
    uvicorn's own keep-alive timer starts only after a response, so a client that sends half a head
    and waits would otherwise hold its connection for ever."""
    from uvicorn.protocols.http.h11_impl import H11Protocol

    class HeaderDeadline(H11Protocol):
        def connection_made(self, transport) -> None:  # type: ignore[override]
            super().connection_made(transport)
            self.head_deadline = self.loop.call_later(timeout_s, self.head_late)

        def head_late(self) -> None:
            if self.cycle is None or self.cycle.response_complete:  # no request being served
                self.transport.close()

        def handle_events(self) -> None:
            super().handle_events()
            if self.cycle is not None and not self.cycle.response_complete:
                self.head_deadline.cancel()  # a whole head came: the request runs on its own time

        def on_response_complete(self) -> None:
            super().on_response_complete()
            self.head_deadline.cancel()
            self.head_deadline = self.loop.call_later(timeout_s, self.head_late)

        def connection_lost(self, exc) -> None:
            self.head_deadline.cancel()
            super().connection_lost(exc)

    return HeaderDeadline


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
        uvicorn.run(
            app,
            host=host,
            port=port,
            log_level="info",
            access_log=access_log,
            http=header_deadline_protocol(settings.header_timeout_s),
            timeout_keep_alive=int(round(settings.keep_alive_s)),
        )
    finally:
        if stop is not None:
            stop.set()
        if thread is not None:
            thread.join(timeout=30)
