"""The RQ classes a meshtex worker runs: jobs in a worker thread (no signals, no fork) whose timeouts the
job itself enforces."""

from __future__ import annotations

import logging

from rq.timeouts import BaseDeathPenalty
from rq.worker import SimpleWorker

log = logging.getLogger("meshtex.worker")


class CooperativeTimeout(BaseDeathPenalty):
    """No alarm signal (it would need the main thread): jobs enforce their time limit themselves, in
    the cancel check they pass to the engine at every step."""

    def setup_death_penalty(self) -> None:
        return None

    def cancel_death_penalty(self) -> None:
        return None


class ThreadSafeWorker(SimpleWorker):
    """SimpleWorker runs jobs in-process; this one also leaves signal handling to its owner and uses no
    alarm, so that ``work()`` may run outside the main thread."""

    death_penalty_class = CooperativeTimeout

    def _install_signal_handlers(self) -> None:
        return None
