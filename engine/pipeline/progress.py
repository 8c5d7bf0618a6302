"""The progress and cancel plumbing every stage shares: a report ``(stage, step, total)``, a cancel
check, and the report of one look among several or one that also checks the cancel."""

from __future__ import annotations

import time
from collections.abc import Callable

from engine.errors import CanceledError

Progress = Callable[[str, int, int], None]
CancelCheck = Callable[[], bool]

CANCEL_EVERY_S = 0.5  # a worker's cancel check reads Redis: at most this often from a stage's reports


def no_progress(stage: str, step: int, total: int) -> None:
    """A report that goes nowhere."""


def check_cancel(should_cancel: CancelCheck | None) -> None:
    if should_cancel is not None and should_cancel():
        raise CanceledError("the job was canceled")


def cancel_checked(report: Progress, should_cancel: CancelCheck | None) -> Progress:
    """``report`` that also checks ``should_cancel`` (at most every :data:`CANCEL_EVERY_S`),
    for stages with no denoising steps of their own (the bake's fits, a scene's materials): they stop
    at their next report after a cancel or the deadline."""
    if should_cancel is None:
        return report
    last = [float("-inf")]

    def checked(stage: str, step: int, total: int) -> None:
        report(stage, step, total)
        now = time.monotonic()
        if now - last[0] >= CANCEL_EVERY_S:
            last[0] = now
            check_cancel(should_cancel)

    return checked


def of_look(report: Progress, j: int, looks: int) -> Progress:
    """The progress of look ``j`` of ``looks`` as one stage's progress over every look."""
    return lambda stage, i, total: report(stage, j * total + i, looks * total)


def offset(report: Progress, stage: str, at: int, total: int | None = None) -> Progress:
    """A part's own steps reported as ``stage``'s, from step ``at`` of ``total`` (None: the part's)."""
    return lambda _stage, i, n: report(stage, at + i, n if total is None else total)
