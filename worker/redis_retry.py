"""Redis calls that wait out an outage: a worker keeps its job and its place while Redis restarts."""

from __future__ import annotations

import logging
import threading
import time

log = logging.getLogger("meshtex.worker")

REDIS_BACKOFF_S = (0.25, 0.5, 1.0, 2.0, 5.0, 10.0)


def redis_errors() -> tuple[type[Exception], ...]:
    from redis.exceptions import BusyLoadingError
    from redis.exceptions import ConnectionError as RedisConnectionError
    from redis.exceptions import TimeoutError as RedisTimeoutError

    return (RedisConnectionError, RedisTimeoutError, BusyLoadingError)


def wait_for_redis(call, stop: threading.Event | None, what: str):
    """Run ``call()`` until Redis answers: a Redis that is down or restarting pauses the job, with
    backoff, instead of failing or losing it."""
    errors = redis_errors()
    for attempt in range(1_000_000):
        try:
            return call()
        except errors as exc:
            delay = REDIS_BACKOFF_S[min(attempt, len(REDIS_BACKOFF_S) - 1)]
            if attempt in (0, 5) or attempt % 30 == 0:
                log.warning("redis unavailable (%s: %s); retrying in %.2f s", what, exc, delay)
            if stop is not None and stop.is_set() and attempt > len(REDIS_BACKOFF_S):
                raise
            time.sleep(delay)
    raise RuntimeError("unreachable")


class PatientRedis:
    """The worker's Redis client for its job records: every command, pipeline and script waits for
    Redis to come back instead of raising (RQ keeps the plain client)."""

    def __init__(self, inner, stop: threading.Event | None = None) -> None:
        self._inner, self._stop = inner, stop

    def __getattr__(self, name):
        attr = getattr(self._inner, name)
        if not callable(attr):
            return attr

        def call(*args, **kwargs):
            return wait_for_redis(lambda: attr(*args, **kwargs), self._stop, name)

        return call

    def pipeline(self, *args, **kwargs):
        return _PatientPipeline(self, args, kwargs)

    def register_script(self, script: str):
        inner = self._inner.register_script(script)

        def run(*args, **kwargs):
            return wait_for_redis(lambda: inner(*args, **kwargs), self._stop, "script")

        return run


class _PatientPipeline:
    """Records its commands and replays them on a fresh pipeline when Redis was away."""

    def __init__(self, owner: PatientRedis, args, kwargs) -> None:
        self._owner, self._args, self._kwargs, self._calls = owner, args, kwargs, []

    def __getattr__(self, name):
        def record(*args, **kwargs):
            self._calls.append((name, args, kwargs))
            return self

        return record

    def execute(self):
        def run():
            pipe = self._owner._inner.pipeline(*self._args, **self._kwargs)
            for name, args, kwargs in self._calls:
                getattr(pipe, name)(*args, **kwargs)
            return pipe.execute()

        return wait_for_redis(run, self._owner._stop, "pipeline")
