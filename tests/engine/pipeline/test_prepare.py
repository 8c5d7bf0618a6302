"""Preparation apart from the model step: what it stores, and that a job from a stored preparation is
the job run in one go."""

from __future__ import annotations

import dataclasses
import threading
import time

import numpy as np
import pytest
import torch

from engine.backends.tiny import load_tiny
from engine.errors import CanceledError
from engine.io.mesh import load_mesh
from engine.io.samples import rough_torus, torus
from engine.params import TextureParams
from engine.pipeline.context import JobContext
from engine.pipeline.prepare import PreparedMismatch, load_prepared, prepare, save_prepared
from engine.pipeline.texture import texture_mesh
from tests.engine.conftest import fast
from tests.engine.scenes import write_scene_glb

FAST = fast(resolution=64, views=2, invert_texture_size=64, latent_texture_size=64)


def _same(a, b) -> None:
    assert torch.equal(a.texture, b.texture)
    assert torch.equal(a.views, b.views)
    assert np.array_equal(a.mesh.uv, b.mesh.uv) and np.array_equal(a.mesh.faces, b.mesh.faces)
    for look_a, look_b in zip(a.looks, b.looks, strict=True):  # every surface and channel of each look
        assert look_a.textures.keys() == look_b.textures.keys()
        for surface, channels in look_a.textures.items():
            assert channels.keys() == look_b.textures[surface].keys()
            for name, texture in channels.items():
                assert torch.equal(texture, look_b.textures[surface][name]), (surface, name)


def test_a_job_from_a_stored_preparation_is_the_job_run_in_one_go(glctx, tiny, tmp_path):
    mesh = torus(segments=24, rings=12, texture_size=64)
    mesh = mesh.with_uv(np.zeros((len(mesh.vertices), 2)), np.arange(len(mesh.vertices)), mesh.faces)
    params = TextureParams(prompt="a ring", uv="unwrap", seed=3, **FAST)
    prep = prepare(mesh, params, glctx=glctx)
    assert prep.unwrap is not None and prep.uv_report.mode == "unwrap"
    size = save_prepared(prep, tmp_path / "p.npz")
    assert 0 < size < 2**20
    loaded = load_prepared(tmp_path / "p.npz", params)
    assert loaded.uv_report == prep.uv_report and loaded.key == prep.key
    for x, y in zip(loaded.unwrap, prep.unwrap):
        assert np.array_equal(x, y) and x.dtype == y.dtype

    whole = texture_mesh(mesh, JobContext(tiny, glctx, params))
    tiny2 = load_tiny(seed=0)
    apart = texture_mesh(mesh, JobContext(tiny2, glctx, params), prepared=loaded)
    _same(whole, apart)
    assert apart.timings["uv"] == pytest.approx(prep.seconds)


@pytest.mark.slow  # >= 10 s: the full tier
def test_a_scene_and_a_materials_selection_keep_their_plan_through_the_file(glctx, tiny, tmp_path):
    mesh = load_mesh(write_scene_glb(tmp_path / "scene.glb"))
    params = TextureParams(prompt="a toy", uv="auto", materials=[0], **FAST)
    prep = prepare(mesh, params, glctx=glctx)
    assert prep.scene_uv is not None and prep.chosen == frozenset({0})
    save_prepared(prep, tmp_path / "p.npz")
    loaded = load_prepared(tmp_path / "p.npz", params)
    assert [p.mode for p in loaded.scene_uv.primitives] == [p.mode for p in prep.scene_uv.primitives]
    assert np.array_equal(loaded.scene_uv.corner_uv, prep.scene_uv.corner_uv)
    whole = texture_mesh(mesh, JobContext(tiny, glctx, params))
    apart = texture_mesh(mesh, JobContext(load_tiny(seed=0), glctx, params), prepared=loaded)
    _same(whole, apart)
    assert apart.chosen_materials == frozenset({0})


def test_a_preparation_is_refused_for_other_parameters_another_mesh_or_a_pickle(glctx, tmp_path):
    mesh = torus(segments=16, rings=8, texture_size=64)
    params = TextureParams(prompt="x", uv="unwrap", **FAST)
    save_prepared(prepare(mesh, params, glctx=glctx), tmp_path / "p.npz")
    other = TextureParams(prompt="x", uv="unwrap", **{**FAST, "texture_size": 1024})
    with pytest.raises(PreparedMismatch, match="other UV or material parameters"):
        load_prepared(tmp_path / "p.npz", other)
    prep = load_prepared(tmp_path / "p.npz", params)
    with pytest.raises(PreparedMismatch, match="faces"):
        prep.target(torus(segments=20, rings=8))
    with pytest.raises(PreparedMismatch):  # through texture_mesh too
        texture_mesh(mesh, JobContext(load_tiny(seed=0), glctx, other), prepared=prep)
    # an object array needs pickle: never loaded
    np.savez(tmp_path / "evil.npz", header=np.array([{"format": 1}], dtype=object))
    with pytest.raises(PreparedMismatch, match="does not read"):
        load_prepared(tmp_path / "evil.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(PreparedMismatch):
        load_prepared(tmp_path / "junk.npz")
    # a deflated member (it could inflate past the cap) is refused before it is read
    z = np.load(tmp_path / "p.npz")
    np.savez_compressed(tmp_path / "deflated.npz", **{k: z[k] for k in z.files})
    with pytest.raises(PreparedMismatch, match="compressed"):
        load_prepared(tmp_path / "deflated.npz")
    # indices out of range fail as a mismatch, not as an IndexError deep in the job
    vmapping, faces, uvs = prep.unwrap
    bad = dataclasses.replace(prep, unwrap=(vmapping + 10_000, faces, uvs))
    with pytest.raises(PreparedMismatch, match="index ranges"):
        bad.target(mesh)


def _xatlas_children() -> list[int]:
    """This process's xatlas children (parallel test workers run their own)."""
    import os
    from pathlib import Path

    found = []
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit():
            try:
                cmd = (proc / "cmdline").read_bytes()
                status = (proc / "status").read_text()
            except OSError:
                continue
            ppid = next((int(line.split()[1]) for line in status.splitlines() if line.startswith("PPid:")), 0)
            if b"engine.geometry.xatlas_child" in cmd and ppid == os.getpid():
                found.append(int(proc.name))
    return found


def test_a_cancel_stops_xatlas_and_its_child(glctx):
    mesh = rough_torus(15_000)  # xatlas starts at once (no projection first) and takes seconds
    params = TextureParams(prompt="x", uv="unwrap", **FAST)
    canceled = threading.Event()
    seen: list[list[int]] = []

    def cancel() -> None:
        seen.append(_xatlas_children())
        canceled.set()

    threading.Timer(1.5, cancel).start()
    start = time.perf_counter()
    with pytest.raises(CanceledError):
        prepare(mesh, params, glctx=glctx, should_cancel=canceled.is_set)
    assert seen and seen[0], "xatlas was running when the cancel came"
    assert not _xatlas_children()  # killed, not left running
    assert time.perf_counter() - start < 8.0  # a hang guard: the poll is every 0.25 s
