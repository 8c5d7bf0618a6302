"""Readers with faults injected, for the child-process parse (service.api.validation): each behaves as
the real loader unless the file asks for its fault, so one test build serves every case."""

from __future__ import annotations

import ctypes
import time
from pathlib import Path

from engine.io.mesh import load_mesh


def faulty_load_mesh(path, *, limits=None):
    """The loader, but a file holding ``#FAULT:<kind>`` crashes, hogs memory, spins or sleeps."""
    head = Path(path).read_bytes()[:200]
    if b"#FAULT:segfault" in head:
        ctypes.string_at(0)  # reads address 0: SIGSEGV, as an out-of-bounds read in a reader would
    if b"#FAULT:hog" in head:
        blocks = []
        while True:  # until the address-space limit answers MemoryError
            blocks.append(bytearray(64 << 20))
    if b"#FAULT:spin" in head:
        while True:
            pass
    if b"#FAULT:unpack" in head:  # as a bundle's unpacking does, then killed at the wall-clock limit
        import tempfile

        from engine.scratch import scratch_prefix

        folder = Path(tempfile.mkdtemp(prefix=scratch_prefix("bundle"), suffix="-faulty-unpack"))
        (folder / "member.bin").write_bytes(b"\0" * (1 << 20))
        time.sleep(30)
    if b"#FAULT:sleep" in head:
        time.sleep(float(head.split(b"#FAULT:sleep", 1)[1].split()[0]))
    if b"#FAULT:raise" in head:
        raise RuntimeError("an unexpected reader failure")
    return load_mesh(path, limits=limits)
