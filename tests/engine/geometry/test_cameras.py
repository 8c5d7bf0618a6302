"""Camera layouts, labels, weights and their matrices."""

from __future__ import annotations

import numpy as np
import pytest

from engine.geometry.cameras import camera_from_direction, make_cameras


@pytest.mark.parametrize("layout", ["sphere", "hemisphere", "ring"])
def test_layouts_give_unit_directions_and_orthonormal_axes(layout):
    cams = make_cameras(8, layout)
    assert len(cams) == 8
    for cam in cams:
        d, r, u = (np.asarray(a) for a in (cam.direction, cam.right, cam.up))
        assert np.linalg.norm(d) == pytest.approx(1.0)
        assert abs(d @ r) < 1e-9 and abs(d @ u) < 1e-9 and abs(r @ u) < 1e-9
        # right-handed: right x up points at the camera (the camera looks along -direction)
        np.testing.assert_allclose(np.cross(r, u), d, atol=1e-9)


def test_hemisphere_stays_above_and_ring_in_the_xz_plane():
    assert all(c.direction[1] >= 0 for c in make_cameras(16, "hemisphere"))
    ring = make_cameras(4, "ring")
    assert all(abs(c.direction[1]) < 1e-12 for c in ring)
    assert [c.label for c in ring] == ["front", "right", "back", "left"]
    np.testing.assert_allclose(ring[0].direction, (0, 0, 1), atol=1e-12)


def test_front_view_convention_plus_y_up_plus_x_right():
    cam = camera_from_direction((0, 0, 1))
    np.testing.assert_allclose(cam.right, (1, 0, 0), atol=1e-12)
    np.testing.assert_allclose(cam.up, (0, 1, 0), atol=1e-12)
    assert cam.label == "front"
    top = camera_from_direction((0, 1, 0))
    assert top.label == "top"
    np.testing.assert_allclose(top.up, (0, 0, -1), atol=1e-12)
    assert camera_from_direction((0, -1, 0)).label == "bottom"
    assert camera_from_direction((0, 0, -1)).label == "back"


def test_explicit_angles_and_front_weight():
    cams = make_cameras(layout="list", angles=[(0, 0), (90, 0), (180, 10)], front_weight=3.0)
    assert [c.label for c in cams] == ["front", "right", "back"]
    assert [c.weight for c in cams] == [3.0, 1.0, 1.0]
    np.testing.assert_allclose(cams[1].direction, (1, 0, 0), atol=1e-12)
    assert cams[2].elevation == pytest.approx(10.0)


def test_view_matrix_puts_the_origin_in_front_of_the_camera():
    for cam in make_cameras(8):
        p = cam.view_matrix() @ np.array([0, 0, 0, 1.0])
        assert p[2] == pytest.approx(-2.0)  # two units ahead, along -z
        clip = cam.projection_matrix() @ p
        assert abs(clip[2]) < 1.0


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"count": 0}, "count"),
        ({"layout": "spiral"}, "layout"),
        ({"layout": "list"}, "angles"),
        ({"margin": 2.0}, "margin"),
        ({"front_weight": 0.0}, "front_weight"),
    ],
)
def test_bad_parameters_name_themselves(kwargs, name):
    with pytest.raises(ValueError, match=name):
        make_cameras(**kwargs)


def _spacing(dirs: np.ndarray) -> np.ndarray:
    """Sorted pairwise angles (a rigid rotation keeps them)."""
    cos = np.clip(dirs @ dirs.T, -1.0, 1.0)
    return np.sort(np.arccos(cos[np.triu_indices(len(dirs), 1)]))


@pytest.mark.parametrize("layout", ["sphere", "hemisphere", "ring"])
@pytest.mark.parametrize("count", [4, 5, 6, 8, 12, 16, 32])
def test_every_layout_has_an_exact_front_view_first(layout, count):
    cams = make_cameras(count, layout, front_weight=2.0)
    front = cams[0]
    np.testing.assert_allclose(front.direction, (0.0, 0.0, 1.0), atol=1e-12)
    np.testing.assert_allclose(front.right, (1.0, 0.0, 0.0), atol=1e-12)
    np.testing.assert_allclose(front.up, (0.0, 1.0, 0.0), atol=1e-12)
    assert front.label == "front" and front.weight == 2.0
    assert front.azimuth == pytest.approx(0.0, abs=1e-9) and front.elevation == pytest.approx(0.0, abs=1e-9)
    if layout == "hemisphere":
        assert all(c.direction[1] >= -1e-12 for c in cams)


@pytest.mark.parametrize("layout", ["sphere", "hemisphere"])
def test_the_front_rotation_keeps_the_fibonacci_spacing(layout):
    from engine.geometry.cameras import fibonacci_directions, fibonacci_hemisphere

    raw = fibonacci_directions(8) if layout == "sphere" else fibonacci_hemisphere(8)
    dirs = np.array([c.direction for c in make_cameras(8, layout)])
    np.testing.assert_allclose(_spacing(dirs), _spacing(raw), atol=1e-9)


@pytest.mark.parametrize(
    ("direction", "label"),
    [
        ((0, 0, 1), "front"),
        ((1, 0, 0), "right"),
        ((-1, 0, 0), "left"),
        ((0, 0, -1), "back"),
        ((1, 0, 1), "front right"),
        ((-1, 0.3, 1), "front left"),
        ((1, 0, -1), "back right"),
        ((-1, -0.5, -1), "back left"),
        ((0.2, 3, 0.1), "top"),
        ((0, -1, 0.2), "bottom"),
    ],
)
def test_labels_follow_from_directions(direction, label):
    assert camera_from_direction(direction).label == label
