"""Progress bars on stderr through tqdm, for the engine commands and ``meshtex submit``."""

from __future__ import annotations

import sys


class ProgressBar:
    """The engine's ``progress(stage, step, total)`` as tqdm bars on stderr, one bar a stage; ``eta_s``
    (from a server) is shown beside the bar when given."""

    def __init__(self, stream=sys.stderr) -> None:
        self.stream, self.stage, self.bar = stream, None, None

    def __call__(self, stage: str, step: int, total: int, eta_s: float | None = None) -> None:
        from tqdm import tqdm

        if stage != self.stage or self.bar is None:
            self.close()
            self.stage = stage
            self.bar = tqdm(total=max(total, 1), desc=f"{stage:>9}", file=self.stream, leave=True, ncols=80)
        if total and self.bar.total != total:
            self.bar.total = total
        self.bar.n = min(step, self.bar.total)
        if eta_s is not None:
            self.bar.set_postfix_str(f"eta {eta_s:.0f}s", refresh=False)
        self.bar.refresh()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None
