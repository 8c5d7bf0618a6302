"""GPU memory as a budget: batched work over views runs in chunks of views sized from free device memory.

A chunk size is an int or ``"auto"``; ``auto`` divides a share of the free memory (CUDA: the driver's
free bytes plus what torch's cache holds; CPU: ``MemAvailable``) by an estimate of one view's cost.
:class:`Chunker` also halves its chunk when CUDA runs out of memory anyway, and keeps the smaller size.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

import torch

FREE_SHARE = 0.6  # of the free memory one op may plan for (the rest: the allocator, fragmentation)


def free_bytes(device: torch.device) -> int:
    """Bytes one op may still allocate on ``device``."""
    if device.type == "cuda":
        free, _ = torch.cuda.mem_get_info(device)
        reserved_unused = torch.cuda.memory_reserved(device) - torch.cuda.memory_allocated(device)
        return int(free + max(0, reserved_unused))
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:  # pragma: no cover - not Linux
        pass
    return 8 << 30


def auto_chunk(count: int, bytes_per_view: float, device: torch.device, *, share: float = FREE_SHARE) -> int:
    """The most views (1..count) whose estimated cost fits ``share`` of the free memory."""
    if count < 1:
        raise ValueError(f"count must be >= 1, got {count}")
    if bytes_per_view <= 0:
        return count
    return max(1, min(count, int(share * free_bytes(device) // bytes_per_view)))


def resolve_chunk(setting: int | str, count: int, bytes_per_view: float, device: torch.device) -> int:
    """``setting`` as a chunk size for ``count`` views: "auto" from free memory, else min(setting, count)."""
    if setting == "auto":
        return auto_chunk(count, bytes_per_view, device)
    if not isinstance(setting, int) or setting < 1:
        raise ValueError(f"view_chunk must be 'auto' or a positive integer, got {setting!r}")
    return min(setting, count)


def slices(count: int, chunk: int) -> Iterator[slice]:
    """Consecutive slices of at most ``chunk`` views covering ``range(count)``."""
    for start in range(0, count, chunk):
        yield slice(start, min(count, start + chunk))


OOM_MESSAGES = ("out of memory", "cublas_status_alloc_failed", "cudnn_status_alloc_failed")


def _is_oom(exc: BaseException) -> bool:
    text = str(exc).lower()
    return isinstance(exc, torch.OutOfMemoryError) or any(m in text for m in OOM_MESSAGES)


class Chunker:
    """Runs a function over chunks of views; on a CUDA out-of-memory error it halves the chunk, frees
    the cache and retries (the smaller size is kept for later calls). ``chunk`` is the current size."""

    def __init__(self, count: int, chunk: int, device: torch.device) -> None:
        if chunk < 1:
            raise ValueError(f"chunk must be >= 1, got {chunk}")
        self.count, self.chunk, self.device = count, min(chunk, count), device

    def _retryable(self, exc: BaseException) -> bool:
        return self.device.type == "cuda" and self.chunk > 1 and _is_oom(exc)

    def _shrink(self) -> None:
        # outside the except block: its traceback no longer pins the failed attempt's tensors
        self.chunk = max(1, self.chunk // 2)
        torch.cuda.empty_cache()

    def map(self, fn: Callable[[slice], torch.Tensor]) -> torch.Tensor:
        """``cat([fn(s) for s in chunks])`` along dim 0."""
        return self.run(lambda chunk: torch.cat([fn(s) for s in slices(self.count, chunk)]))

    def run(self, fn: Callable[[int], object]) -> object:
        """``fn(chunk)`` for a whole pass that iterates its own chunks (e.g. a chunked backward that
        must restart from scratch after an out-of-memory error)."""
        while True:
            try:
                return fn(self.chunk)
            except RuntimeError as exc:
                if not self._retryable(exc):
                    raise
            self._shrink()
