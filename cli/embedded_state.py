"""The embedded mode's in-process Redis kept across restarts: every key (strings, hashes, lists, sets,
sorted sets, streams, with their TTLs) written to a JSON file under the data folder every few seconds
and at shutdown, and read back at start. Development mode only: a farm runs a real Redis."""

from __future__ import annotations

import base64
import json
import logging
import os
import threading
from pathlib import Path

log = logging.getLogger("meshtex")
VERSION = 1


def _b(value: bytes | str) -> str:
    return base64.b64encode(value if isinstance(value, bytes) else value.encode()).decode()


def _u(text: str) -> bytes:
    return base64.b64decode(text)


def dump(r) -> list[dict]:
    """Every key of ``r`` as {"key", "type", "ttl_ms", "value"} (bytes as base64)."""
    out = []
    for key in r.scan_iter(count=1000):
        kind = r.type(key)
        kind = kind.decode() if isinstance(kind, bytes) else kind
        if kind == "string":
            value = r.get(key)
            value = None if value is None else _b(value)
        elif kind == "hash":
            value = {_b(k): _b(v) for k, v in r.hgetall(key).items()}
        elif kind == "list":
            value = [_b(v) for v in r.lrange(key, 0, -1)]
        elif kind == "set":
            value = sorted(_b(v) for v in r.smembers(key))
        elif kind == "zset":
            value = [[_b(m), s] for m, s in r.zrange(key, 0, -1, withscores=True)]
        elif kind == "stream":
            value = [[_b(i), {_b(k): _b(v) for k, v in f.items()}] for i, f in r.xrange(key)]
        else:
            continue
        if value is None:
            continue
        ttl = r.pttl(key)
        out.append({"key": _b(key), "type": kind, "ttl_ms": ttl if ttl and ttl > 0 else None, "value": value})
    return out


def load(r, entries: list[dict]) -> int:
    """Write ``entries`` (from :func:`dump`) into ``r``; the number of keys restored."""
    n = 0
    for e in entries:
        key, kind, value = _u(e["key"]), e["type"], e["value"]
        if kind == "string":
            r.set(key, _u(value))
        elif kind == "hash" and value:
            r.hset(key, mapping={_u(k): _u(v) for k, v in value.items()})
        elif kind == "list" and value:
            r.rpush(key, *[_u(v) for v in value])
        elif kind == "set" and value:
            r.sadd(key, *[_u(v) for v in value])
        elif kind == "zset" and value:
            r.zadd(key, {_u(m): s for m, s in value})
        elif kind == "stream":
            for i, fields in value:
                r.xadd(key, {_u(k): _u(v) for k, v in fields.items()}, id=_u(i))
        else:
            continue
        if e.get("ttl_ms"):
            r.pexpire(key, int(e["ttl_ms"]))
        n += 1
    return n


def save(r, path: Path) -> None:
    """Write :func:`dump` of ``r`` to ``path`` (a temporary file, then renamed)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps({"version": VERSION, "keys": dump(r)}))
    os.replace(tmp, path)


def restore(r, path: Path) -> int:
    """Load ``path`` into ``r`` if it exists; an unreadable file is set aside (``.bad``), not fatal."""
    if not path.is_file():
        return 0
    try:
        doc = json.loads(path.read_text())
        if doc.get("version") != VERSION:
            raise ValueError(f"version {doc.get('version')!r}")
        n = load(r, doc["keys"])
    except (ValueError, KeyError, TypeError) as exc:
        log.warning("the embedded state %s cannot be read (%s): set aside, starting empty", path, exc)
        os.replace(path, path.with_suffix(".bad"))
        return 0
    log.warning("embedded mode: %d keys of the last run restored from %s", n, path)
    return n


class Keeper:
    """Saves ``r`` to ``path`` every ``every_s`` seconds on a daemon thread, and once more at
    :meth:`stop`."""

    def __init__(self, r, path: Path, every_s: float) -> None:
        self.r, self.path, self.every_s = r, path, every_s
        self.halt = threading.Event()
        self.thread = threading.Thread(target=self.run, name="meshtex-embedded-state", daemon=True)

    def start(self) -> Keeper:
        self.thread.start()
        return self

    def run(self) -> None:
        while not self.halt.wait(self.every_s):
            self.save()

    def save(self) -> None:
        try:
            save(self.r, self.path)
        except Exception as exc:  # a full disk must not stop the service; the next save tries again
            log.warning("the embedded state could not be saved to %s: %s", self.path, exc)

    def stop(self) -> None:
        self.halt.set()
        self.thread.join(timeout=10)
        self.save()
