"""Names of the scratch files and folders the engine and the service make in the temporary directory:
each carries its process id, so that what a killed process left can be traced to it and removed
(``service.domain.scratch.sweep_scratch``, and a parent whose child was killed)."""

from __future__ import annotations

import os

PREFIX = "meshtex-"


def scratch_prefix(kind: str, pid: int | None = None) -> str:
    """``meshtex-<kind>-p<pid>-`` (this process's pid by default)."""
    return f"{PREFIX}{kind}-p{os.getpid() if pid is None else pid}-"
