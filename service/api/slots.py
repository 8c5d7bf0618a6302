"""Bounded concurrency for the API's long or costly operations (event streams, upload validations)."""

from __future__ import annotations

from collections.abc import Callable


class Slots:
    """Slots counted in all and per key. ``acquire`` checks and counts in one step; the event loop runs
    it without an await in between, so concurrent callers cannot all pass the check."""

    def __init__(self, total: int, per_key: int) -> None:
        self.total, self.per_key = total, per_key
        self.open = 0
        self.by_key: dict[str, int] = {}

    def full(self) -> bool:
        return self.open >= self.total

    def acquire(self, owner: str) -> Callable[[], None] | None:
        """A release function for one slot of ``owner``'s, or None when all or the key's are taken."""
        if self.open >= self.total or self.by_key.get(owner, 0) >= self.per_key:
            return None
        self.open += 1
        self.by_key[owner] = self.by_key.get(owner, 0) + 1
        released = False

        def release() -> None:
            nonlocal released
            if not released:
                released = True
                self.open -= 1
                self.by_key[owner] -= 1
                if not self.by_key[owner]:
                    del self.by_key[owner]

        return release
