"""What killed processes leave behind goes: scratch whose process is gone, old scratch without a pid,
and storage writers' stale .part files; what a live process or a running write holds stays."""

from __future__ import annotations

import os
import time

from service.domain.scratch import scratch_prefix, sweep_leftovers, sweep_scratch
from service.domain.storage import LocalStorage


def _dead_pid() -> int:
    """A pid no process can have (past the kernel's pid_max), so never reused under the test."""
    with open("/proc/sys/kernel/pid_max") as fh:
        return int(fh.read()) + 1


def _age(path, seconds: float) -> None:
    then = time.time() - seconds
    os.utime(path, (then, then))


def test_scratch_of_dead_processes_and_old_unowned_scratch_go(tmp_path):
    dead = tmp_path / f"meshtex-job-p{_dead_pid()}-abc"
    (dead / "input").mkdir(parents=True)
    (dead / "input" / "mesh.glb").write_bytes(b"x" * 1000)
    _age(dead, 120)
    mine = tmp_path / f"{scratch_prefix('job')}live"
    mine.mkdir()
    _age(mine, 10_000)
    spool = tmp_path / f"meshtex-upload-p{_dead_pid()}-x.obj"
    spool.write_bytes(b"v 0 0 0\n")
    _age(spool, 120)
    just_made = tmp_path / f"meshtex-job-p{_dead_pid()}-new"  # another namespace's, a second old
    just_made.mkdir()
    old_bundle = tmp_path / "meshtex-bundle-q1w2"
    old_bundle.mkdir()
    _age(old_bundle, 7 * 3600)
    young_bundle = tmp_path / "meshtex-xatlas-r3t4"
    young_bundle.mkdir()
    other = tmp_path / "someone-elses"
    other.mkdir()
    _age(other, 10**6)
    assert sweep_scratch(tmp_path) == 3
    left = sorted(p.name for p in tmp_path.iterdir())
    assert left == sorted([mine.name, just_made.name, young_bundle.name, other.name])


def test_stale_part_files_go_and_live_writes_stay(tmp_path):
    storage = LocalStorage(tmp_path / "store")
    storage.put_bytes("jobs/a/out/model.glb", b"glb")
    stale = storage.root / "jobs/a/out/.texture.png.0123.part"
    stale.write_bytes(b"x" * 300)
    _age(stale, 2 * 3600)
    with storage.writer("jobs/b/input/mesh.obj") as fh:  # a write under way
        fh.write(b"v 0 0 0\n")
        assert sweep_leftovers(storage)["partials"] == 1
    assert (
        not stale.exists()
        and storage.exists("jobs/a/out/model.glb")
        and storage.exists("jobs/b/input/mesh.obj")
    )
