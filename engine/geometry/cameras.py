"""Stage 3, cameras: orthographic views around the normalized mesh. +Y is up, the front looks along +Z.

A view at azimuth ``az`` and elevation ``el`` (degrees) sits in direction
``(sin(az) cos(el), sin(el), cos(az) cos(el))`` from the origin and looks at it; azimuth 0 elevation 0 is
the front view (the camera on +Z, image right is +X, image up is +Y).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from engine.params import LAYOUTS

CAMERA_DISTANCE = 2.0


@dataclass(frozen=True)
class Camera:
    """One orthographic view.

    direction: unit vector from the origin to the camera. right, up: unit image axes in world space.
    half_extent: half the side of the square view volume (the normalized mesh has radius 1).
    center: the point the view is centred on, in the image plane through the origin (a framed fill view
    looks at part of the mesh; (0, 0, 0) for the layout's views). framing: "full" or "zoom".
    """

    direction: tuple[float, float, float]
    right: tuple[float, float, float]
    up: tuple[float, float, float]
    half_extent: float
    label: str
    weight: float = 1.0
    azimuth: float = 0.0
    elevation: float = 0.0
    center: tuple[float, float, float] = (0.0, 0.0, 0.0)
    framing: str = "full"

    def view_matrix(self) -> np.ndarray:
        """(4, 4) world to view (camera looks along -z), column-vector convention."""
        d, r, u = (np.asarray(a, dtype=np.float64) for a in (self.direction, self.right, self.up))
        eye = np.asarray(self.center, dtype=np.float64) + d * CAMERA_DISTANCE
        m = np.eye(4)
        m[0, :3], m[1, :3], m[2, :3] = r, u, d
        m[:3, 3] = -m[:3, :3] @ eye
        return m

    def projection_matrix(self) -> np.ndarray:
        """(4, 4) orthographic view to clip; depth covers distances [near, far] from the camera plane."""
        near, far = CAMERA_DISTANCE - 1.5, CAMERA_DISTANCE + 1.5
        e = self.half_extent
        m = np.eye(4)
        m[0, 0] = m[1, 1] = 1.0 / e
        m[2, 2] = -2.0 / (far - near)
        m[2, 3] = -(far + near) / (far - near)
        return m


HORIZONTAL_LABELS = ("front", "front right", "right", "back right", "back", "back left", "left", "front left")


def _label(direction: np.ndarray) -> str:
    """What an artist calls the view from ``direction``: top/bottom above 60 degrees of elevation, else
    one of eight 45-degree sectors of azimuth (``right`` is the camera on +X, the viewer's right when
    facing the front, as in Maya's and Blender's right view)."""
    x, y, z = (float(a) for a in direction)
    el = math.degrees(math.asin(max(-1.0, min(1.0, y))))
    if el > 60.0:
        return "top"
    if el < -60.0:
        return "bottom"
    az = math.degrees(math.atan2(x, z)) % 360.0
    return HORIZONTAL_LABELS[int(((az + 22.5) % 360.0) // 45.0)]


def camera_from_direction(direction: Sequence[float], *, margin: float = 0.05, weight: float = 1.0) -> Camera:
    """A camera looking at the origin from ``direction`` (any length, not zero)."""
    d = np.asarray(direction, dtype=np.float64)
    n = float(np.linalg.norm(d))
    if not np.isfinite(n) or n == 0.0:
        raise ValueError(f"direction must be a non-zero finite vector, got {tuple(direction)}")
    d = d / n
    world_up = np.array([0.0, 1.0, 0.0]) if abs(d[1]) < 0.999 else np.array([0.0, 0.0, -np.sign(d[1])])
    forward = -d
    right = np.cross(forward, world_up)
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    az = math.degrees(math.atan2(d[0], d[2]))
    el = math.degrees(math.asin(max(-1.0, min(1.0, d[1]))))
    return Camera(
        direction=tuple(float(a) for a in d),  # type: ignore[arg-type]
        right=tuple(float(a) for a in right),  # type: ignore[arg-type]
        up=tuple(float(a) for a in up),  # type: ignore[arg-type]
        half_extent=1.0 + margin,
        label=_label(d),
        weight=weight,
        azimuth=az,
        elevation=el,
    )


def direction_from_angles(azimuth: float, elevation: float) -> np.ndarray:
    """Unit direction for azimuth/elevation in degrees."""
    a, e = math.radians(azimuth), math.radians(elevation)
    return np.array([math.sin(a) * math.cos(e), math.sin(e), math.cos(a) * math.cos(e)])


def fibonacci_directions(count: int) -> np.ndarray:
    """(count, 3) Fibonacci points on the unit sphere, from the top down."""
    i = np.arange(count, dtype=np.float64)
    y = 1.0 - (2.0 * i + 1.0) / count
    r = np.sqrt(np.clip(1.0 - y * y, 0.0, 1.0))
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    return np.stack([r * np.sin(phi), y, r * np.cos(phi)], axis=1)


def fibonacci_hemisphere(count: int) -> np.ndarray:
    """(count, 3) Fibonacci points on the upper hemisphere, the first one on the horizon."""
    i = np.arange(count, dtype=np.float64)
    y = i / count
    r = np.sqrt(np.clip(1.0 - y * y, 0.0, 1.0))
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    return np.stack([r * np.sin(phi), y, r * np.cos(phi)], axis=1)


def rotate_to_front(dirs: np.ndarray) -> np.ndarray:
    """Rotate a point set rigidly (its spacing kept) so that its point nearest the horizon looks exactly
    at the front (+Z): a turn about +Y to azimuth 0, then a tilt about +X to elevation 0. The front
    point comes first, the others keep their order."""
    j = int(np.argmin(np.abs(dirs[:, 1]) - 1e-9 * dirs[:, 2]))
    x, y, z = dirs[j]
    yaw = -math.atan2(x, z)
    cy, sy = math.cos(yaw), math.sin(yaw)
    turn = np.array([[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]])
    pitch = math.asin(max(-1.0, min(1.0, y)))  # tilt the point down to the horizon
    cp, sp = math.cos(pitch), math.sin(pitch)
    tilt = np.array([[1.0, 0.0, 0.0], [0.0, cp, -sp], [0.0, sp, cp]])
    out = dirs @ (tilt @ turn).T
    out[j] = (0.0, 0.0, 1.0)  # exact, not 1e-17 away
    return np.roll(out, -j, axis=0)  # the front view first


def make_cameras(
    count: int = 8,
    layout: str = "sphere",
    *,
    angles: Sequence[tuple[float, float]] | None = None,
    margin: float = 0.05,
    front_weight: float = 1.0,
    ring_elevation: float = 0.0,
) -> list[Camera]:
    """Cameras for a layout: ``sphere`` and ``hemisphere`` (Fibonacci points, rotated rigidly so that
    with 4 or more views one looks exactly at the front), ``ring`` (XZ plane from the front), or ``list``
    with explicit ``angles`` as (azimuth, elevation) degrees. Views labelled front get ``front_weight``."""
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
    if not 0.0 <= margin <= 1.0:
        raise ValueError(f"margin must be in [0, 1], got {margin}")
    if not 0.0 < front_weight <= 100.0:
        raise ValueError(f"front_weight must be in (0, 100], got {front_weight}")
    if layout == "list":
        if not angles:
            raise ValueError("angles must list (azimuth, elevation) pairs for layout 'list'")
        dirs = np.stack([direction_from_angles(a, e) for a, e in angles])
    else:
        if not 1 <= count <= 64:
            raise ValueError(f"count must be in [1, 64], got {count}")
        if layout == "ring":
            az = np.arange(count) * 360.0 / count
            dirs = np.stack([direction_from_angles(a, ring_elevation) for a in az])
        else:
            dirs = fibonacci_directions(count) if layout == "sphere" else fibonacci_hemisphere(count)
            if count >= 4:
                dirs = rotate_to_front(dirs)
    cams = [camera_from_direction(d, margin=margin) for d in dirs]
    return [Camera(**{**c.__dict__, "weight": front_weight if c.label == "front" else 1.0}) for c in cams]


def preview_cameras(count: int = 8) -> list[Camera]:
    """A turntable ring at 20 degrees of elevation plus views from above and below."""
    ring = [(i * 360.0 / count, 20.0) for i in range(count)]
    return make_cameras(layout="list", angles=[*ring, (30.0, 70.0), (210.0, -60.0)])
