"""Progress for the engine commands and ``meshtex submit``/``wait`` on stderr: a tqdm bar a stage on a
terminal, one line a stage elsewhere (a log, a CI job)."""

from __future__ import annotations

import sys
import time

BAR_FORMAT = "{desc}: {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt} [{elapsed}]{postfix}"


class ProgressBar:
    """The engine's ``progress(stage, step, total)``: on a terminal one tqdm bar a stage (no rate:
    the steps come in jumps); elsewhere a line as each stage ends, with its steps and seconds.
    ``eta_s`` (from a server) is shown beside the bar when given."""

    def __init__(self, stream=sys.stderr, tty: bool | None = None) -> None:
        self.stream, self.stage, self.bar = stream, None, None
        self.tty = stream.isatty() if tty is None else tty
        self.step, self.total, self.started = 0, 0, time.monotonic()

    def __call__(self, stage: str, step: int, total: int, eta_s: float | None = None) -> None:
        if stage != self.stage:
            self.close()
            self.stage, self.started = stage, time.monotonic()
            if self.tty:
                from tqdm import tqdm

                self.bar = tqdm(
                    total=max(total, 1), desc=f"{stage:>9}", file=self.stream, leave=True, ncols=80,
                    bar_format=BAR_FORMAT,
                )  # fmt: skip
        self.step, self.total = step, total
        if self.bar is None:
            return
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
        elif self.stage is not None and self.stage != "done" and not self.tty:
            seconds = time.monotonic() - self.started
            steps = f"{self.step}/{self.total} " if self.total > 1 else ""  # a one-step stage: its time
            print(f"{self.stage:>9}: {steps}in {seconds:.1f} s", file=self.stream, flush=True)
        self.stage = None
