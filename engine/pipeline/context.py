"""The job context: what every stage of a texture job needs, in one frozen value."""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch

from engine.backends.base import DiffusionBackend
from engine.chunks import MemoryBudget
from engine.geometry.raster import GLContext
from engine.params import TextureParams
from engine.pipeline.progress import CancelCheck, Progress, cancel_checked, check_cancel, no_progress, of_look


@dataclass(frozen=True)
class JobContext:
    """One texture job's context: the loaded ``backend`` (its device is the job's), the GL context,
    the parameters, the memory budget on the device (None: none, every chunk at its given size; a job
    has one: :func:`engine.pipeline.texture.texture_mesh` makes the device's "auto" budget where none
    is given), the progress report ``(stage, step, total)`` (None: none) and the cancel check (None:
    never)."""

    backend: DiffusionBackend
    glctx: GLContext
    params: TextureParams
    memory: MemoryBudget | None = None
    progress: Progress = no_progress
    should_cancel: CancelCheck | None = None

    def __post_init__(self) -> None:
        if self.progress is None:  # None is "no report", as for every other optional part
            object.__setattr__(self, "progress", no_progress)

    @classmethod
    def create(
        cls,
        backend: DiffusionBackend,
        glctx: GLContext,
        params: TextureParams,
        *,
        memory_budget: str | int | None = None,
        progress: Progress | None = None,
        should_cancel: CancelCheck | None = None,
    ) -> JobContext:
        """A job's context under a fresh memory budget on the backend's device (``memory_budget``:
        bytes, a size such as "6GiB", "auto" or None for auto)."""
        memory = MemoryBudget.for_device(backend.device, memory_budget)
        return cls(backend, glctx, params, memory, progress or no_progress, should_cancel)

    @property
    def device(self) -> torch.device:
        return self.backend.device

    def check_cancel(self) -> None:
        """Raise :class:`engine.errors.CanceledError` when the job was canceled."""
        check_cancel(self.should_cancel)

    def with_params(self, **update) -> JobContext:
        """The context with ``params`` updated (a look's prompt and seed, a pass's own steps)."""
        return replace(self, params=self.params.model_copy(update=update))

    def with_progress(self, progress: Progress) -> JobContext:
        return replace(self, progress=progress)

    def of_look(self, j: int, looks: int) -> JobContext:
        """The context of look ``j`` of ``looks``: its progress is one share of each stage's."""
        return self.with_progress(of_look(self.progress, j, looks))

    def checked(self) -> JobContext:
        """The context whose progress also checks the cancel (for stages with no steps of their own)."""
        return self.with_progress(cancel_checked(self.progress, self.should_cancel))
