"""Scratch files that a killed process leaves in the temporary directory: a worker's job directory, the
API's upload spools, the engine's unpacked bundles and unwraps. Names that carry their process id
(``meshtex-<kind>-p<pid>-...``) go once that process is gone; the others once they are old."""

from __future__ import annotations

import os
import re
import shutil
import tempfile
import time
from pathlib import Path

from engine.scratch import PREFIX, scratch_prefix

__all__ = ["PREFIX", "remove_scratch_of", "scratch_prefix", "sweep_leftovers", "sweep_scratch"]
_PID = re.compile(r"^meshtex-[a-z]+-p(\d+)-")
# a dead owner's scratch goes after this (a process of another PID namespace sharing /tmp may have
# just made it); scratch without an owner's pid, after max_age_s
MIN_AGE_S = 60.0


def remove_entry(entry: Path) -> None:
    """Remove a scratch file or folder (a link itself, never what it points at)."""
    if entry.is_dir() and not entry.is_symlink():
        shutil.rmtree(entry, ignore_errors=True)
    else:
        entry.unlink(missing_ok=True)


def remove_scratch_of(pid: int, root: Path | None = None) -> int:
    """Remove what the process ``pid`` (a child that was killed) left under ``root``: its scratch is
    its parent's to remove, at once, not the sweep's hours later. Returns how many entries went."""
    root = Path(root or tempfile.gettempdir())
    removed = 0
    for entry in root.glob(f"{PREFIX}*-p{int(pid)}-*"):
        remove_entry(entry)
        removed += 1
    return removed


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process: alive
        return True
    return True


def sweep_scratch(root: Path | None = None, *, max_age_s: float = 6 * 3600, now: float | None = None) -> int:
    """Remove meshtex scratch under ``root`` (the temporary directory) whose process is gone, or, for
    names without a pid, that nothing touched for ``max_age_s``; returns how many entries went."""
    root = Path(root or tempfile.gettempdir())
    now = time.time() if now is None else now
    removed = 0
    try:
        entries = [e for e in root.iterdir() if e.name.startswith(PREFIX)]
    except OSError:
        return 0
    for entry in entries:
        try:
            age = now - entry.lstat().st_mtime
        except OSError:
            continue
        match = _PID.match(entry.name)
        if match:
            if int(match.group(1)) == os.getpid() or _alive(int(match.group(1))) or age < MIN_AGE_S:
                continue
        elif age < max_age_s:
            continue
        remove_entry(entry)
        removed += 1
    return removed


# a storage writer's .part file that nothing wrote to for this long belongs to a killed process
PARTIAL_MAX_AGE_S = 3600.0


def sweep_leftovers(storage) -> dict[str, int]:
    """What killed processes left: the store's unfinished writes and this host's scratch."""
    return {"partials": storage.sweep_partials(PARTIAL_MAX_AGE_S), "scratch": sweep_scratch()}
