"""live_workers against the size of the keyspace (issue 20): the old SCAN of the worker keys against the
live-worker set that the heartbeats keep. Starts its own redis-server on a free port.

    .venv/bin/python bench/bench_live_workers.py
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import redis
from _common import redis_server

from service.domain.store import JobStore


def _best_ms(fn, runs: int = 5) -> float:
    best = float("inf")
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best * 1000


def main() -> None:
    with redis_server() as port:
        r = redis.Redis(port=port)
        store = JobStore(r)

        def scan() -> list[dict]:  # what live_workers did before
            found = (r.get(key) for key in r.scan_iter(match=f"{store.p}:worker:*", count=100))
            return [json.loads(raw) for raw in found if raw]

        for i in range(4):
            store.beat(f"w{i}", {"name": f"w{i}"}, 60)
        made = 0
        for size in (100_000, 400_000):
            pipe = r.pipeline(transaction=False)
            for i in range(made, size):
                pipe.set(f"{store.p}:job:{i}", "x")
                if i % 10_000 == 0:
                    pipe.execute()
            pipe.execute()
            made = size
            assert len(scan()) == len(store.live_workers()) == 4
            old_ms, new_ms = _best_ms(scan), _best_ms(store.live_workers)
            print(f"{size:>7} keys: scan {old_ms:8.2f} ms, set {new_ms:6.2f} ms")


if __name__ == "__main__":
    main()
