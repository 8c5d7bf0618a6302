"""Generated sample meshes with UVs and procedural textures (the project's own sample, and test data)."""

from __future__ import annotations

import math
from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np

from engine.meshdata import Material, Mesh

if TYPE_CHECKING:
    from engine.geometry.raster import GLContext


def procedural_texture(size: int = 512, seed: int = 0) -> np.ndarray:
    """(size, size, 4) uint8: smooth colour waves plus an asymmetric marker near the top-left corner."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:size, 0:size] / float(size)
    channels = []
    for _ in range(3):
        acc = np.full_like(x, 0.5)
        for _ in range(3):
            fx, fy = rng.integers(1, 4, size=2)
            phase = rng.uniform(0, 2 * np.pi)
            acc += 0.15 * np.sin(2 * np.pi * (fx * x + fy * y) + phase)
        channels.append(acc)
    img = np.clip(np.stack(channels, axis=-1), 0.05, 0.95)
    # marker: a red L in the top-left quarter (top = v near 1)
    img[int(0.08 * size) : int(0.30 * size), int(0.08 * size) : int(0.13 * size)] = (0.9, 0.1, 0.1)
    img[int(0.25 * size) : int(0.30 * size), int(0.08 * size) : int(0.22 * size)] = (0.9, 0.1, 0.1)
    rgba = np.concatenate([img, np.ones_like(img[..., :1])], axis=-1)
    return (rgba * 255.0 + 0.5).astype(np.uint8)


def torus(
    major: float = 1.0, minor: float = 0.4, segments: int = 64, rings: int = 32, texture_size: int = 512
) -> Mesh:
    """A textured torus around +Y with periodic UVs (seam vertices duplicated)."""
    u = np.linspace(0.0, 1.0, segments + 1)
    v = np.linspace(0.0, 1.0, rings + 1)
    uu, vv = np.meshgrid(u, v, indexing="ij")
    theta, phi = 2 * np.pi * uu, 2 * np.pi * vv
    x = (major + minor * np.cos(phi)) * np.sin(theta)
    z = (major + minor * np.cos(phi)) * np.cos(theta)
    y = minor * np.sin(phi)
    return grid_mesh(np.stack([x, y, z], axis=-1), np.stack([uu, vv], axis=-1), "torus", texture_size)


def grid_mesh(points: np.ndarray, uvs: np.ndarray, name: str, texture_size: int, flip: bool = False) -> Mesh:
    """A textured mesh of a (U, V, 3) grid of points with (U, V, 2) UVs, two triangles a cell (wound
    the other way with ``flip``), the procedural texture as its one material."""
    rows, cols = points.shape[:2]
    idx = np.arange(rows * cols).reshape(rows, cols)
    a, b = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel()
    c, d = idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    tris = (
        (np.stack([a, c, b], 1), np.stack([a, d, c], 1))
        if flip
        else (np.stack([a, b, c], 1), np.stack([a, c, d], 1))
    )
    faces = np.concatenate(tris)
    return Mesh(
        vertices=points.reshape(-1, 3),
        faces=faces.astype(np.int64),
        uv=uvs.reshape(-1, 2),
        face_material=np.zeros(len(faces), np.int64),
        materials=(Material(name, image=procedural_texture(texture_size)),),
        source_format="generated",
        name=name,
    )


def cup(segments: int = 48, texture_size: int = 256) -> Mesh:
    """A deep cup around +Y (outer wall, rim, inner wall, inner floor): a mesh with a concavity that the
    sphere of views sees little of, so that the fill adds views; UVs run around and along its profile."""
    # (radius, height) along the profile, from the outer floor's centre over the rim to the inner one's
    profile = np.array(
        [[1e-3, -1.0], [0.6, -1.0], [0.6, 1.0], [0.5, 1.0], [0.5, -0.8], [1e-3, -0.8]], dtype=np.float64
    )
    steps = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(profile, axis=0), axis=1))]
    v = steps / steps[-1]
    u = np.linspace(0.0, 1.0, segments + 1)
    uu, vv = np.meshgrid(u, v, indexing="ij")
    theta = 2 * np.pi * uu
    r = np.broadcast_to(profile[:, 0], uu.shape)
    y = np.broadcast_to(profile[:, 1], uu.shape)
    points = np.stack([r * np.sin(theta), y, r * np.cos(theta)], axis=-1)
    return grid_mesh(points, np.stack([uu, vv], axis=-1), "cup", texture_size, flip=True)


def quad(texture: np.ndarray | None = None, size: float = 1.0) -> Mesh:
    """A square in the z = 0 plane facing +Z, uv (0, 0) at (-size, -size) and (1, 1) at (size, size)."""
    verts = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], np.float64) * size
    uvs = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float64)
    faces = np.array([[0, 1, 2], [0, 2, 3]], np.int64)
    image = procedural_texture(256) if texture is None else texture
    return Mesh(
        verts, faces, uvs, np.zeros(2, np.int64), (Material("quad", image=image),), "generated", "quad"
    )


def box_with_marker_faces(texture_size: int = 256) -> Mesh:
    """A unit cube with each side mapped to its own cell of a 3 x 2 atlas (+X, -X, +Y, -Y, +Z, -Z), each
    cell a distinct colour with a dark corner marker at the cell's top-left (as seen from outside)."""
    colors = [
        (0.9, 0.2, 0.2),
        (0.2, 0.8, 0.8),
        (0.2, 0.9, 0.2),
        (0.8, 0.2, 0.8),
        (0.2, 0.2, 0.9),
        (0.9, 0.9, 0.2),
    ]
    # (normal, right, up) as seen from outside, +Y up for the sides
    sides = [
        ((1, 0, 0), (0, 0, -1), (0, 1, 0)),
        ((-1, 0, 0), (0, 0, 1), (0, 1, 0)),
        ((0, 1, 0), (1, 0, 0), (0, 0, -1)),
        ((0, -1, 0), (1, 0, 0), (0, 0, 1)),
        ((0, 0, 1), (1, 0, 0), (0, 1, 0)),
        ((0, 0, -1), (-1, 0, 0), (0, 1, 0)),
    ]
    img = np.zeros((2 * texture_size, 3 * texture_size, 3))
    verts, uvs, faces = [], [], []
    for i, ((n, r, up), col) in enumerate(zip(sides, colors)):
        cx, cy = i % 3, i // 3
        cell = img[cy * texture_size : (cy + 1) * texture_size, cx * texture_size : (cx + 1) * texture_size]
        cell[:] = col
        m = texture_size // 4
        cell[m // 2 : m, m // 2 : m] = 0.05  # top-left marker
        n_, r_, u_ = (np.asarray(a, np.float64) for a in (n, r, up))
        base = len(verts)
        for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
            verts.append(0.5 * (n_ + sx * r_ + sy * u_))
            uu = (cx + (sx + 1) / 2 * 0.98 + 0.01) / 3.0
            vv = 1.0 - (cy + (1 - (sy + 1) / 2) * 0.98 + 0.01) / 2.0
            uvs.append((uu, vv))
        faces += [(base, base + 1, base + 2), (base, base + 2, base + 3)]
    # the atlas is 3:2; pad it to a square texture with the top rows holding the cells
    square = np.zeros((3 * texture_size, 3 * texture_size, 3))
    square[: 2 * texture_size] = img
    uvs_arr = np.asarray(uvs)
    uvs_arr[:, 1] = 1.0 - (1.0 - uvs_arr[:, 1]) * (2.0 / 3.0)
    rgba = np.concatenate([square, np.ones_like(square[..., :1])], axis=-1)
    return Mesh(
        np.asarray(verts),
        np.asarray(faces, np.int64),
        uvs_arr,
        np.zeros(len(faces), np.int64),
        (Material("box", image=(rgba * 255 + 0.5).astype(np.uint8)),),
        "generated",
        "box",
    )


def rough_torus(faces: int, seed: int = 0, roughness: float = 0.005) -> Mesh:
    """A textured torus of about ``faces`` faces, its surface displaced by noise along the normal (a
    scan's roughness: ``roughness`` of the tube radius, about a quarter of an edge at 500k faces), with
    its periodic UVs."""
    rings = max(4, int(round(math.sqrt(faces / 4))))
    segments = max(4, int(round(faces / (2 * rings))))
    mesh = torus(segments=segments, rings=rings, texture_size=1024)
    v = mesh.vertices
    key = np.round(v, 6)
    _, inverse = np.unique(key, axis=0, return_inverse=True)  # seam copies move together
    noise = np.random.default_rng(seed).normal(size=inverse.max() + 1)[inverse.reshape(-1)] * roughness * 0.4
    ring_center = v * np.array([1, 0, 1]) / np.maximum(np.linalg.norm(v[:, [0, 2]], axis=1), 1e-9)[:, None]
    normal = v - ring_center
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-9)
    return replace(mesh, vertices=v + noise[:, None] * normal)


FILL_ORANGE = (230, 120, 20)


def two_reference_torus() -> tuple[Mesh, Mesh]:
    """One torus with two references for the fill's oracle tests and figures: A the procedural texture
    (what the main pass paints), B flat :data:`FILL_ORANGE` (what the fill paints)."""
    shape = torus(segments=48, rings=24, texture_size=256)
    a = shape.with_texture(procedural_texture(256, seed=0), "a")
    orange = np.zeros((256, 256, 4), np.uint8)
    orange[...] = (*FILL_ORANGE, 255)
    return a, shape.with_texture(orange, "b")


def concept_art(
    glctx: GLContext,
    mesh: Mesh,
    angles: tuple[float, float],
    size: int = 256,
    scale: float = 1.0,
    shift: tuple[float, float] = (0.0, 0.0),
) -> bytes:
    """A PNG of ``mesh``'s own colours from the view at ``angles`` (azimuth, elevation in degrees) on a
    transparent background, drawn ``scale`` times as large and moved by ``shift`` (shares of the
    image), as concept art of the mesh would be: the ``references`` tests' and benchmarks' art."""
    import io

    from PIL import Image

    from engine.geometry.cameras import camera_from_direction, direction_from_angles
    from engine.geometry.raster import rasterize
    from engine.geometry.render import material_colors

    cam = camera_from_direction(direction_from_angles(*angles))
    g = rasterize(
        glctx, mesh.normalized_vertices(), mesh.faces, [cam], size, uv=mesh.uv, face_mask=mesh.valid_faces()
    )
    rgb = (material_colors(mesh, g)[0].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
    im = Image.fromarray(np.dstack([rgb, g.mask[0].numpy().astype(np.uint8) * 255]), "RGBA")
    if scale != 1.0 or shift != (0, 0):
        small = im.resize((int(size * scale), int(size * scale)), Image.BILINEAR)
        canvas = Image.new("RGBA", (size, size), (0, 0, 0, 0))
        at = (
            (size - small.size[0]) // 2 + int(shift[0] * size),
            (size - small.size[1]) // 2 + int(shift[1] * size),
        )
        canvas.paste(small, at, small)
        im = canvas
    buf = io.BytesIO()
    im.save(buf, "PNG")
    return buf.getvalue()
