"""An upload's full parse, away from the API process: each mesh is read in a child process with memory,
CPU-time and wall-clock limits, so that a file that crashes a reader, or needs more than the limits,
is refused with a code while the API keeps serving.

Children are forked from a ``forkserver`` (a clean process started once, with the readers imported,
and one BLAS thread, so that a child's threads do not eat its address-space limit), not from the API
process with its threads. The cheap checks (sniffing, sizes,
declared counts) stay in the API; the full parse runs here. The number of parses running at once is
bounded in all and per key (:class:`service.api.slots.Slots`): a parse's wait holds one thread of the
event loop's pool, so one caller can never fill it.
"""

from __future__ import annotations

import contextlib
import importlib
import json
import logging
import multiprocessing
import os
import signal
import traceback
from dataclasses import dataclass

from engine.meshdata import MeshLimits
from service.domain.scratch import remove_scratch_of

log = logging.getLogger("meshtex.api")

# what a child imports once, in the fork server, rather than on every upload
PRELOAD = (
    "engine.io.mesh",
    "engine.io.mask",
    "engine.io.reference_image",
    "engine.io.obj",
    "engine.io.scene",
    "engine.io.gltf_io",
    "trimesh",
    "pygltflib",
)
TARGET = "engine.io.mesh:load_mesh"
MASK_TARGET = "engine.io.mask:check_mask"  # an images job's mask, read in a child the same way
REFERENCE_TARGET = "engine.io.reference_image:check_reference"  # a texture job's concept art, too
MAX_MESSAGE = 2000
MAX_CHOICES = 1 << 20  # the materials' (index, name) pairs an ok answer carries, as JSON


@dataclass(frozen=True)
class ParseLimits:
    """What one child may use: ``memory_bytes`` of address space above its start, ``cpu_s`` seconds of
    CPU time and ``wall_s`` seconds in all (0: no limit)."""

    memory_bytes: int
    cpu_s: int
    wall_s: float


@dataclass(frozen=True)
class ParseOutcome:
    """How a child's parse ended. ``status`` is "ok", "refused" (the reader's own ``code`` and
    ``message``), "memory", "timeout", "crashed" (``message`` says how) or "unavailable" (no child
    could be started)."""

    status: str
    code: str = ""
    message: str = ""

    def material_choices(self) -> list[tuple[int, str]] | None:
        """An ok parse's materials, (index, name), as ``engine.io.mesh.material_choices`` gives them; None
        when the reader did not say (a list cut at MAX_CHOICES: the worker checks the selection)."""
        if self.status != "ok" or not self.message:
            return None
        try:
            return [(int(i), str(n)) for i, n in json.loads(self.message)]
        except ValueError:
            return None


def _one_thread_env() -> None:
    # the fork server inherits these when it starts: one BLAS/OpenMP thread and two malloc arenas
    for name, value in (("OPENBLAS_NUM_THREADS", "1"), ("OMP_NUM_THREADS", "1"), ("MALLOC_ARENA_MAX", "2")):
        os.environ.setdefault(name, value)


def _resolve(target: str):
    module, _, name = target.partition(":")
    return getattr(importlib.import_module(module), name)


def _vm_size() -> int:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith("VmSize:"):
                return int(line.split()[1]) * 1024
    return 0  # pragma: no cover - not Linux


def _child(conn, target: str, path: str, mesh_limits: MeshLimits, limits: ParseLimits) -> None:
    import resource

    from engine.errors import MeshError
    from engine.io.mesh import material_choices
    from engine.meshdata import Mesh

    try:
        resource.setrlimit(resource.RLIMIT_CORE, (0, 0))  # a crash leaves no core file behind
        if limits.memory_bytes:
            cap = _vm_size() + limits.memory_bytes
            resource.setrlimit(resource.RLIMIT_AS, (cap, cap))
        if limits.cpu_s:
            resource.setrlimit(resource.RLIMIT_CPU, (limits.cpu_s, limits.cpu_s + 1))
        mesh = _resolve(target)(path, limits=mesh_limits)
        choices = material_choices(mesh) if isinstance(mesh, Mesh) else []
        conn.send(("ok", "", json.dumps(choices)[:MAX_CHOICES]))
    except MeshError as exc:
        if exc.code == "file_too_large" and "too large to load" in exc.message:
            conn.send(("memory", "", ""))  # a reader's own MemoryError, as the loader words it
        else:
            conn.send(("refused", exc.code, exc.message[:MAX_MESSAGE]))
    except MemoryError:
        conn.send(("memory", "", ""))
    except BaseException as exc:  # the reader's own failure: told to the log
        detail = "".join(traceback.format_exception(exc))[-MAX_MESSAGE:]
        conn.send(("error", type(exc).__name__, detail))
    finally:
        conn.close()


class MeshParser:
    """Runs ``target`` (a dotted ``module:function`` taking ``(path, limits=MeshLimits)``; the loader
    by default) on an upload in a child process under ``limits``."""

    def __init__(self, limits: ParseLimits, target: str = TARGET) -> None:
        self.limits, self.target = limits, target
        self._ctx = multiprocessing.get_context("forkserver")

    def start(self) -> None:
        """Start the fork server now (it imports the readers once), not on the first upload."""
        _one_thread_env()
        self._ctx.set_forkserver_preload(list(PRELOAD))
        from multiprocessing import forkserver

        forkserver.ensure_running()

    def parse(self, path: str, mesh_limits: MeshLimits) -> ParseOutcome:
        """Blocking: the child's outcome (run it in a worker thread)."""
        receive, send = self._ctx.Pipe(duplex=False)
        proc = self._ctx.Process(
            target=_child, args=(send, self.target, str(path), mesh_limits, self.limits), daemon=True
        )
        _one_thread_env()  # for a fork server started (again) here
        try:
            proc.start()
        except (OSError, EOFError, RuntimeError) as exc:  # no process (limits of the host, no fork server)
            log.error("no child process for an upload's read: %s", exc)
            receive.close()
            send.close()
            return ParseOutcome("unavailable", message=str(exc))
        send.close()
        message, timed_out = None, False
        try:
            if receive.poll(self.limits.wall_s or None):
                message = receive.recv()
            else:
                timed_out = True
        except EOFError:  # the child died before it answered
            pass
        finally:
            receive.close()
        if not timed_out:
            proc.join(10.0)  # it answered or died: its exit status is on its way
        if proc.is_alive():
            proc.kill()
            proc.join()
        if proc.pid is not None and proc.exitcode != 0:  # what a killed reader unpacked is ours to remove
            remove_scratch_of(proc.pid)
        if timed_out:
            return ParseOutcome("timeout", message=f"the parse ran past {self.limits.wall_s:g} s")
        if message is None and proc.exitcode == 255:  # the fork server itself died: not the file's fault
            with contextlib.suppress(ProcessLookupError):
                os.kill(proc.pid, signal.SIGKILL)  # its child may live on, orphaned
            return ParseOutcome("unavailable", message="the fork server ended during the read")
        if message is None:
            return self._died(proc.exitcode)
        status, code, text = message
        if status == "error":
            log.warning("an upload's reader failed in its child process: %s", text)
            return ParseOutcome("crashed", code, f"the reader raised {code}")
        return ParseOutcome(status, code, text)

    def _died(self, exitcode: int | None) -> ParseOutcome:
        if exitcode == -signal.SIGXCPU:  # the CPU limit
            return ParseOutcome("timeout", message="the parse ran past its CPU limit")
        if exitcode == -signal.SIGKILL:  # the kernel's (or a cgroup's) out-of-memory killer
            return ParseOutcome("memory", message="the reader was killed, out of memory")
        if exitcode is None:  # pragma: no cover - joined above
            return ParseOutcome("crashed", message="the reader's process did not end")
        name = signal.Signals(-exitcode).name if exitcode < 0 else f"status {exitcode}"
        log.warning("an upload's reader died in its child process (%s)", name)
        return ParseOutcome("crashed", message=f"the reader died ({name})")
