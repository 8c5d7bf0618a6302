"""Memory as a budget: batched work over views runs in chunks of views sized from the job's memory budget
and the cost of one view, measured on the first chunk.

A :class:`MemoryBudget` is the peak a job may take the process's memory on its device to, the resident
model included (CUDA: ``torch.cuda.max_memory_allocated``; CPU: the process's RSS high-water mark). A
:class:`Chunker` with the setting ``"auto"`` runs its first chunk with one view while the budget's
:class:`MemoryProbe` watches the high-water mark, then takes as many views per chunk as the room left
under the budget holds at that measured cost. An explicit chunk size is kept. On a CUDA out-of-memory
error a chunker halves its chunk and retries (the last resort).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator

import torch

from engine.params import default_memory_budget, parse_memory

# of the room left under the budget that chunks may plan for: the rest absorbs allocator slack and the
# small per-chunk costs the first chunk's measurement cannot separate from the per-view cost (at 0.9 a
# loaded 2-core runner once ended a 2.6-view CPU budget 0.3 MB over; its margins ran 13-60 MB)
ROOM_SHARE = 0.8


class MemoryProbe(ABC):
    """Reads one device's memory: what is in use now and the high-water mark since the last reset."""

    device: torch.device

    @abstractmethod
    def current(self) -> int:
        """Bytes in use now."""

    @abstractmethod
    def peak(self) -> int:
        """The most bytes in use since the last :meth:`reset_peak` (or since the process started)."""

    @abstractmethod
    def reset_peak(self) -> None:
        """Start a new high-water mark at the current use."""

    def settle(self) -> None:
        """Hand memory that is freed but still counted as in use back, before a chunk runs."""
        return None  # CUDA's counters see live tensors only


class CudaProbe(MemoryProbe):
    """torch's allocator on a CUDA device: ``memory_allocated`` and ``max_memory_allocated``."""

    def __init__(self, device: torch.device) -> None:
        self.device = device

    def current(self) -> int:
        return int(torch.cuda.memory_allocated(self.device))

    def peak(self) -> int:
        return int(torch.cuda.max_memory_allocated(self.device))

    def reset_peak(self) -> None:
        torch.cuda.reset_peak_memory_stats(self.device)


@functools.cache  # find_library runs ldconfig in a subprocess: once a process, not once a probe
def _libc_trim() -> Callable[[], None]:
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        trim = libc.malloc_trim
    except (OSError, AttributeError):  # pragma: no cover - not glibc
        return lambda: None
    trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
    return lambda: trim(0)


class HostProbe(MemoryProbe):
    """The process's resident set on Linux: ``VmRSS`` and ``VmHWM`` of /proc/self/status. A reset
    first hands freed heap pages back to the system (``malloc_trim``: otherwise a chunk that reuses
    memory freed earlier would look free), then restarts the high-water mark (``clear_refs`` 5)."""

    def __init__(self) -> None:
        self.device = torch.device("cpu")
        self._trim = _libc_trim()

    @staticmethod
    def _status(field: str) -> int:
        try:
            with open("/proc/self/status") as fh:
                for line in fh:
                    if line.startswith(field + ":"):
                        return int(line.split()[1]) * 1024
        except OSError:  # pragma: no cover - not Linux
            pass
        import resource

        return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024

    def current(self) -> int:
        return self._status("VmRSS")

    def peak(self) -> int:
        return self._status("VmHWM")

    def settle(self) -> None:
        # glibc keeps freed heap resident; a chunk of another size often cannot reuse it, so without
        # this the resident set grows by the last chunk's size on every change of chunk size
        self._trim()

    def reset_peak(self) -> None:
        self._trim()
        try:
            with open("/proc/self/clear_refs", "w") as fh:
                fh.write("5")
        except OSError:  # pragma: no cover - no procfs: the mark keeps the process's whole peak
            pass


def probe_for(device: torch.device) -> MemoryProbe:
    return CudaProbe(device) if device.type == "cuda" else HostProbe()


def resident_bytes(budget: MemoryBudget) -> int:
    """What a job cannot have of its budget: on CUDA the bytes torch holds now (between jobs, the
    models). A CPU process's resident set is not counted: it holds the interpreter, the API in dev mode
    and freed heap that the allocator keeps for reuse; counting it, a long-lived process would end up
    refusing every job."""
    return budget.probe.current() if budget.device.type == "cuda" else 0


class MemoryBudget:
    """A job's memory budget on one device: ``limit`` bytes that the process's memory there may reach
    during the job, the resident model included. It keeps the job's own peak across the probe's resets
    (:meth:`job_peak`) and what each stage chose (:meth:`report`, for the manifest)."""

    def __init__(self, limit: int, probe: MemoryProbe) -> None:
        if limit < 1:
            raise ValueError(f"limit must be a positive number of bytes, got {limit}")
        self.limit, self.probe = int(limit), probe
        self.stages: dict[str, dict] = {}
        self._peak = 0
        self._active = False

    @classmethod
    def for_device(cls, device: torch.device | str, setting: str | int | None = "auto") -> MemoryBudget:
        """The budget ``setting`` (bytes, "12GiB", "auto") on ``device`` with its real probe."""
        device = torch.device(device)
        kind = "cuda" if device.type == "cuda" else "cpu"
        value = parse_memory(setting if setting is not None else "auto", "memory_budget")
        limit = default_memory_budget(kind) if value is None else value
        return cls(limit, probe_for(device))

    @property
    def device(self) -> torch.device:
        return self.probe.device

    def start(self) -> None:
        """A job begins: its peak counts from the memory in use now."""
        self.probe.reset_peak()
        self._peak = self.probe.current()
        self._active = True

    def observe(self) -> int:
        """Fold the probe's high-water mark into the job's peak; returns the job's peak so far."""
        self._peak = max(self._peak, self.probe.peak())
        return self._peak

    def job_peak(self) -> int:
        """The most bytes in use on the device since :meth:`start` (the probe's mark if never started)."""
        return self.observe() if self._active else self.probe.peak()

    def begin_measure(self) -> int:
        """Restart the probe's mark (the job's peak kept); returns the bytes in use now."""
        self.observe()
        self.probe.reset_peak()
        return self.probe.current()

    def end_measure(self, base: int) -> int:
        """Bytes above ``base`` that the work since :meth:`begin_measure` took at its peak."""
        peak = self.probe.peak()
        self.observe()
        return max(0, peak - base)

    def fit(self, count: int, per_view: float, base: int) -> int:
        """Views per chunk (1..count) whose cost fits the room left under the limit above ``base``."""
        if per_view <= 0:
            return count
        room = ROOM_SHARE * (self.limit - base)
        return max(1, min(count, int(room // per_view)))

    def settle(self) -> None:
        """Before a chunk: fold the mark into the job's peak, then let the probe settle."""
        self.observe()
        self.probe.settle()

    def room(self) -> int:
        """Bytes a stage without views to chunk may plan for now: a share of what is left under the limit."""
        return max(0, int(ROOM_SHARE * (self.limit - self.probe.current())))

    def record(self, stage: str, **info) -> None:
        self.stages[stage] = {**self.stages.get(stage, {}), **info}

    def report(self) -> dict:
        """The budget, each stage's chunk and measured per-view cost, and the job's peak (bytes)."""
        return {
            "device": str(self.device),
            "budget_bytes": self.limit,
            "budget_gib": round(self.limit / 2**30, 3),
            "peak_bytes": self.job_peak(),
            "peak_gib": round(self.job_peak() / 2**30, 3),
            "within_budget": self.job_peak() <= self.limit,
            "stages": self.stages,
        }


def slices(count: int, chunk: int, start: int = 0) -> Iterator[slice]:
    """Consecutive slices of at most ``chunk`` views covering ``range(start, count)``."""
    for a in range(start, count, chunk):
        yield slice(a, min(count, a + chunk))


def check_chunk_setting(setting: int | str) -> None:
    if setting != "auto" and (not isinstance(setting, int) or isinstance(setting, bool) or setting < 1):
        raise ValueError(f"view_chunk must be 'auto' or a positive integer, got {setting!r}")


OOM_MESSAGES = ("out of memory", "cublas_status_alloc_failed", "cudnn_status_alloc_failed")


def _is_oom(exc: BaseException) -> bool:
    text = str(exc).lower()
    return isinstance(exc, torch.OutOfMemoryError) or any(m in text for m in OOM_MESSAGES)


class Chunker:
    """Runs work over ``count`` views in chunks of views.

    ``setting`` is a chunk size or ``"auto"``. With "auto" and a ``budget``, the first pass runs its
    first chunk with one view and measures it; the rest of that pass and every later pass take
    ``budget.fit`` views at the measured cost (recorded under ``stage``). ``fallback``, when given, is
    a switch for a mode that costs less memory per view at some speed (decoder checkpointing): it is
    tried, and measured on the next view, only when the plain cost fits fewer than all views, and is
    kept only if it fits more. Without a budget, "auto" takes all views at once. On a CUDA
    out-of-memory error the chunk halves and the pass restarts (:meth:`run`); the smaller size is kept.
    ``chunk`` is the current size (None until measured).
    """

    def __init__(
        self,
        count: int,
        setting: int | str,
        device: torch.device,
        *,
        budget: MemoryBudget | None = None,
        stage: str = "",
        fallback: Callable[[bool], bool] | None = None,
    ) -> None:
        if count < 1:
            raise ValueError(f"count must be >= 1, got {count}")
        check_chunk_setting(setting)
        self.count, self.device, self.budget, self.stage = count, device, budget, stage
        self.fallback, self.fallback_on = fallback, False
        self.measured = setting == "auto" and budget is not None
        self.chunk: int | None = (
            None if self.measured else (count if setting == "auto" else min(setting, count))
        )
        if budget is not None and stage:
            budget.record(stage, setting=setting, views=count)
            if not self.measured:
                budget.record(stage, chunk=self.chunk)

    def slices(self) -> Iterator[slice]:
        """One pass over the views, chunk by chunk (the first pass of "auto" measures as it goes)."""
        if self.chunk is not None:
            yield from self._settled(slices(self.count, self.chunk))
            return
        budget = self.budget
        base = budget.begin_measure()
        yield slice(0, 1)
        plain = max(1, budget.end_measure(base))
        fit = budget.fit(self.count, plain, base)
        info: dict = {"per_view_bytes": plain, "chunk": fit}
        if self.fallback is not None:
            info["checkpointing"] = False
        start = 1
        if fit < self.count and self.fallback is not None and self.count > 1 and self.fallback(True):
            base = budget.begin_measure()
            yield slice(1, 2)
            cheap = max(1, budget.end_measure(base))
            start = 2
            fit_cheap = budget.fit(self.count, cheap, base)
            info["per_view_bytes_checkpointed"] = cheap
            if fit_cheap > fit:
                fit, self.fallback_on = fit_cheap, True
                info.update(chunk=fit, checkpointing=True)
            else:
                self.fallback(False)
        self.chunk = fit
        budget.record(self.stage, **info)
        yield from self._settled(slices(self.count, fit, start))

    def _settled(self, parts: Iterator[slice]) -> Iterator[slice]:
        for part in parts:
            if self.budget is not None:
                self.budget.settle()
            yield part

    def _retryable(self, exc: BaseException) -> bool:
        return self.device.type == "cuda" and (self.chunk or 1) > 1 and _is_oom(exc)

    def _shrink(self) -> None:
        # outside the except block: its traceback no longer pins the failed attempt's tensors
        self.chunk = max(1, (self.chunk or 2) // 2)
        if self.budget is not None and self.stage:
            self.budget.record(self.stage, chunk=self.chunk, halved_on_oom=True)
        torch.cuda.empty_cache()

    def map(self, fn: Callable[[slice], torch.Tensor]) -> torch.Tensor:
        """``cat([fn(s) for s in chunks])`` along dim 0."""
        return self.run(lambda: torch.cat([fn(s) for s in self.slices()]))

    def run(self, fn: Callable[[], object]) -> object:
        """``fn()`` for a whole pass that iterates :meth:`slices` itself (e.g. a chunked backward that
        must restart from scratch after an out-of-memory error)."""
        while True:
            try:
                return fn()
            except RuntimeError as exc:
                if not self._retryable(exc):
                    raise
            self._shrink()
