"""A job of the add-on in its own thread (no bpy here): submit, follow the server's record, download the
result. Blender's main thread reads :meth:`JobRun.snapshot` from a timer and applies the result."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, replace

from .client import TERMINAL, Client, ServerError

POLL_S = 0.5


@dataclass(frozen=True)
class Snapshot:
    """What the panel shows: ``status`` (submitting, queued, running, downloading, succeeded, failed,
    canceled), the server's ``stage``, ``step`` of ``total``, ``eta_s``, the job id, an error's
    ``code`` and ``message``; ``result``: the textured GLB's bytes once downloaded."""

    status: str = "submitting"
    job_id: str = ""
    stage: str = ""
    step: int = 0
    total: int = 0
    eta_s: float | None = None
    code: str = ""
    message: str = ""
    result: bytes | None = None

    @property
    def ended(self) -> bool:
        return self.status in TERMINAL and (self.status != "succeeded" or self.result is not None)

    @property
    def fraction(self) -> float:
        return min(1.0, self.step / self.total) if self.total else 0.0


class JobRun:
    """One job: ``start()`` posts ``glb`` with ``params`` and follows it; ``cancel()`` asks the server."""

    def __init__(self, client: Client, glb: bytes, filename: str, params: dict, sleep=time.sleep) -> None:
        self.client, self.glb, self.filename, self.params, self.sleep = client, glb, filename, params, sleep
        self.lock = threading.Lock()
        self.state = Snapshot()
        self.thread = threading.Thread(target=self._run, name="meshtex-job", daemon=True)

    def start(self) -> JobRun:
        self.thread.start()
        return self

    def snapshot(self) -> Snapshot:
        with self.lock:
            return self.state

    def _set(self, **fields) -> None:
        with self.lock:
            self.state = replace(self.state, **fields)

    def cancel(self) -> None:
        """Ask the server to cancel (in a thread of its own: the UI never waits on the network)."""
        job_id = self.snapshot().job_id

        def ask() -> None:
            try:
                self.client.cancel(job_id)
            except ServerError as exc:
                self._set(message=f"cancel: {exc}")

        if job_id:
            threading.Thread(target=ask, name="meshtex-cancel", daemon=True).start()

    def _run(self) -> None:
        try:
            job = self.client.submit(self.glb, self.filename, self.params, sleep=self.sleep)
            self._set(status=job.get("status", "queued"), job_id=job["id"])
            while job.get("status") not in TERMINAL:
                self.sleep(POLL_S)
                job = self.client.job(job["id"])
                p = job.get("progress") or {}
                self._set(
                    status=job["status"], stage=p.get("stage") or "", step=int(p.get("step") or 0),
                    total=int(p.get("total") or 0), eta_s=p.get("eta_s"),
                )  # fmt: skip
            if job["status"] != "succeeded":
                err = job.get("error") or {}
                self._set(
                    status=job["status"], code=err.get("code", job["status"]), message=err.get("message", "")
                )
                return
            url = (job.get("artifacts") or {}).get("model.glb")
            if not url:
                raise ServerError(0, "no_glb", "the job succeeded without a model.glb (ask for outputs glb)")
            self._set(status="downloading")
            data = self.client.download(url)
            self._set(status="succeeded", result=data)
        except ServerError as exc:
            self._set(status="failed", code=exc.code, message=exc.message)
        except Exception as exc:  # the panel shows it; Blender never sees a traceback
            self._set(status="failed", code="client_error", message=f"{type(exc).__name__}: {exc}")
