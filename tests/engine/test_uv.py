"""UV modes, UV quality figures and the isolation of xatlas crashes."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from engine.errors import UVError
from engine.mesh import Material, Mesh
from engine.samples import torus
from engine.uv import prepare_uv, run_xatlas, uv_quality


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
