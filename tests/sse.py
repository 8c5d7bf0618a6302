"""A small Server-Sent Events reader for the tests (an httpx streaming response in, events out)."""

from __future__ import annotations

import json
from collections.abc import Iterable, Iterator


def parse_sse(lines: Iterable[str]) -> Iterator[dict]:
    """Yield {"id", "event", "data"} per event block; comments (pings) are skipped."""
    cur: dict = {}
    for line in lines:
        if line.startswith("id: "):
            cur["id"] = line[4:]
        elif line.startswith("event: "):
            cur["event"] = line[7:]
        elif line.startswith("data: "):
            cur["data"] = json.loads(line[6:])
        elif line == "" and "event" in cur:
            yield cur
            cur = {}
