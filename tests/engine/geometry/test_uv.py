"""UV modes, UV quality figures and the isolation of xatlas crashes."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from engine.errors import UVError
from engine.geometry.uv import prepare_uv, run_xatlas, uv_quality
from engine.io.samples import torus
from engine.meshdata import Material, Mesh


def _plain(tm: trimesh.Trimesh, uv=None) -> Mesh:
    return Mesh(
        np.asarray(tm.vertices, np.float64),
        np.asarray(tm.faces, np.int64),
        uv,
        np.zeros(len(tm.faces), np.int64),
        (Material("m", base_color=(0.5, 0.5, 0.5, 1.0)),),
    )


def test_keep_and_auto_keep_good_uvs(glctx):
    mesh = torus(segments=16, rings=8, texture_size=32)
    for mode in ("keep", "auto"):
        out, report = prepare_uv(mesh, mode, glctx)
        assert out is mesh and report.mode == "keep"
        assert report.utilization > 0.95 and report.overlap < 0.01


def test_keep_without_uvs_is_a_clear_error(glctx):
    mesh = _plain(trimesh.creation.box())
    with pytest.raises(UVError) as err:
        prepare_uv(mesh, "keep", glctx)
    assert err.value.code == "no_uv"


def test_auto_unwraps_missing_or_overlapping_uvs(glctx):
    box = trimesh.creation.box()
    out, report = prepare_uv(_plain(box), "auto", glctx)
    assert report.mode == "unwrap" and report.attempts >= 1
    assert out.num_faces == len(box.faces)
    np.testing.assert_array_equal(
        out.vertices[out.faces], np.asarray(box.vertices)[box.faces]
    )  # same surface
    assert np.isfinite(out.uv).all() and out.uv.min() >= 0 and out.uv.max() <= 1
    assert report.overlap < 0.01 and report.utilization > 0.3
    # every face mapped onto the same UV triangle: heavy overlap, so auto unwraps
    stacked = _plain(box)
    uv = np.zeros((len(box.vertices), 2))
    uv[:, 0] = np.linspace(0.1, 0.9, len(uv))
    uv[:, 1] = np.linspace(0.9, 0.1, len(uv)) ** 2
    stacked = Mesh(stacked.vertices, stacked.faces, uv, stacked.face_material, stacked.materials)
    _util, overlap = uv_quality(glctx, uv, box.faces)
    assert overlap > 0.05
    _, report = prepare_uv(stacked, "auto", glctx)
    assert report.mode == "unwrap" and "overlap" in report.reason


def test_unwrap_failure_is_reported_not_fatal():
    box = trimesh.creation.box()
    with pytest.raises(UVError) as err:
        run_xatlas(box.vertices, box.faces, timeout_s=0.001)
    assert err.value.code == "uv_unwrap_failed"
    assert "attempt 2" in err.value.message


@pytest.mark.slow
def test_xatlas_crash_is_isolated_and_retried_with_jitter():
    # An exact icosphere(6) makes xatlas segfault (upstream jpcy/xatlas#151); the jittered retry works.
    sphere = trimesh.creation.icosphere(subdivisions=6)
    vmapping, faces, uvs, attempts = run_xatlas(sphere.vertices, sphere.faces, timeout_s=240)
    assert attempts == 2
    assert len(faces) == len(sphere.faces) and len(uvs) == len(vmapping)
    np.testing.assert_allclose(
        np.asarray(sphere.vertices)[vmapping][faces], np.asarray(sphere.vertices)[sphere.faces], atol=0
    )


def _jittered_sphere(subdivisions: int, noise: float, seed: int = 0) -> trimesh.Trimesh:
    s = trimesh.creation.icosphere(subdivisions=subdivisions)
    rng = np.random.default_rng(seed)
    return trimesh.Trimesh(
        s.vertices * (1 + noise * rng.normal(size=(len(s.vertices), 1))), s.faces, process=False
    )


def _check_atlas(vertices, faces, atlas, glctx) -> tuple[float, float]:
    """The atlas keeps every face (in order, on the same positions), its UVs are in [0, 1], no triangle
    is flipped within a chart, and the charts' boxes are disjoint."""
    assert len(atlas.faces) == len(faces)
    np.testing.assert_array_equal(atlas.vmapping[atlas.faces], faces)
    assert np.isfinite(atlas.uvs).all() and atlas.uvs.min() >= 0 and atlas.uvs.max() <= 1
    tri = atlas.uvs[atlas.faces]
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    signed = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    # projection charts keep the faces' winding: no triangle folds over its neighbours
    assert (signed >= -1e-12).all()
    n = int(atlas.chart.max()) + 1
    lo = np.full((n, 2), np.inf)
    hi = np.full((n, 2), -np.inf)
    np.minimum.at(lo, atlas.chart, tri.min(1))
    np.maximum.at(hi, atlas.chart, tri.max(1))
    apart = (lo[:, None, 0] >= hi[None, :, 0]) | (lo[None, :, 0] >= hi[:, None, 0])
    apart |= (lo[:, None, 1] >= hi[None, :, 1]) | (lo[None, :, 1] >= hi[:, None, 1])
    np.fill_diagonal(apart, True)
    assert apart.all(), "two charts' boxes overlap"
    return uv_quality(glctx, atlas.uvs, atlas.faces, 512)


def test_projection_unwrap_makes_valid_disjoint_charts(glctx):
    from engine.geometry.uv_project import project_unwrap

    noisy = _jittered_sphere(4, 0.01)
    parts = trimesh.util.concatenate(
        [trimesh.creation.box(), trimesh.creation.torus(1.0, 0.3).apply_translation([3, 0, 0])]
    )
    for tm in (noisy, parts):
        atlas = project_unwrap(tm.vertices, tm.faces, resolution=512)
        util, overlap = _check_atlas(np.asarray(tm.vertices), np.asarray(tm.faces), atlas, glctx)
        assert util >= 0.4 and overlap < 1e-3, (util, overlap)


def test_unwrap_falls_back_to_the_projection_when_xatlas_runs_out_of_time(glctx, monkeypatch):
    from engine.geometry.uv import unwrap
    from engine.io.samples import rough_torus

    scan = rough_torus(60_000)
    v, f = scan.normalized_vertices(), scan.faces
    # xatlas is tried whatever the estimate says, and its child process is given what is left of a 2.5 s
    # budget: it times out. The projection is made after, not first, so that a loaded runner's slower
    # projection cannot use up the budget before xatlas starts.
    from engine.geometry.uv_estimate import XatlasEstimate

    monkeypatch.setattr(
        "engine.geometry.uv.estimate_xatlas", lambda v, f, **kw: XatlasEstimate(0.1, 0.5, 1, len(f), len(f))
    )
    monkeypatch.setattr("engine.geometry.uv.PROJECT_FIRST_FACES", 10**9)
    budget = 2.5
    made = unwrap(v, f, resolution=512, budget_s=budget)
    assert made.method == "projection" and "timed out" in made.fallback
    _check_atlas(v, f, made, glctx)
    # through the stage: the report (and so the manifest) says which method and why
    out, report = prepare_uv(scan, "unwrap", glctx, texture_size=512, budget_s=budget)
    assert report.method == "projection" and report.charts == made.charts and "timed out" in report.fallback
    assert report.overlap < 1e-3 and report.utilization > 0.45 and out.num_faces == len(f)
    # the child is stopped at the budget: an xatlas run to the end takes about 7 s here
    assert report.seconds < budget + 8.0
    # a mesh that the estimate says xatlas cannot finish is not tried at all
    monkeypatch.undo()
    made = unwrap(v, f, resolution=512, budget_s=2.5)
    assert made.method == "projection" and "would need at least" in made.fallback
    assert made.attempts == 2 and made.estimate is not None and made.estimate.noise > 0.4
    # with time enough, xatlas's atlas as before
    small = _jittered_sphere(3, 0.002)
    made = unwrap(small.vertices, small.faces, resolution=512, budget_s=120)
    assert made.method == "xatlas" and made.fallback == "" and made.charts > 0
