"""The mesh types every reader returns: a :class:`Mesh` with its :class:`Material` s, and the
:class:`MeshLimits` a load runs under, with the helpers that turn a reader's materials into ours."""

from __future__ import annotations

import io
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class MeshLimits:
    """Input limits; the service fills them from its settings."""

    max_bytes: int = 256 * 1024 * 1024
    max_faces: int = 500_000
    # what a .zip bundle may unpack to (None: max_bytes, so that what is parsed is never larger than a
    # plain upload could be); its members' declared sizes are checked before any is inflated
    max_bundle_bytes: int | None = None
    max_bundle_members: int = 256
    max_image_pixels: int = 64 * 1024 * 1024  # one decoded texture (8192 x 8192)
    max_total_image_pixels: int = 256 * 1024 * 1024  # all of a mesh's decoded textures (1 GiB of RGBA)
    max_placements: int = 20_000  # glTF primitives placed by all nodes together (each costs a copy)
    # entries of each glTF top-level array (nodes, meshes, accessors, ...), checked on the plain JSON
    # before the document model is built (pygltflib takes about 0.75 ms an entry here)
    max_gltf_entries: int = 10_000
    # materials of a file (an OBJ's usemtl slots, a glTF's materials): each costs the bake a fit and a
    # texture of its own
    max_materials: int = 256
    textures: bool = True  # False: geometry only (the API's validation decodes no image)
    # whether a lone file may read the files beside it (a .gltf's buffers, an OBJ's MTL): yes on the
    # command line; not for an upload, whose folder is not its own (only a bundle's members are read)
    side_files: bool = True

    @property
    def bundle_bytes(self) -> int:
        return self.max_bytes if self.max_bundle_bytes is None else self.max_bundle_bytes


@dataclass(frozen=True)
class Material:
    """A base colour: ``base_color`` RGBA factor in [0, 1] times an optional sRGB ``image``.

    ``image``: (H, W, 4) uint8, row 0 is the top of the texture (v = 1).
    """

    name: str
    base_color: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    image: np.ndarray | None = field(default=None, repr=False)


@dataclass(frozen=True, eq=False)
class Mesh:
    """A flattened triangle mesh in the input's own coordinates.

    vertices: (V, 3) float64. faces: (F, 3) int64. uv: (V, 2) float64 in the OpenGL convention (v up),
    NaN where a part has no UVs, or None when no part has any. face_material: (F,) int64 into
    ``materials``. scene: for a binary glTF, the :class:`engine.io.scene.SceneMap` from each face back to
    its primitive (face order is kept by every copy below), else None. obj: for an OBJ, the
    :class:`engine.io.obj.ObjLayout` of its objects, groups and MTL blocks by face, else None.
    """

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray | None
    face_material: np.ndarray
    materials: tuple[Material, ...]
    source_format: str = "obj"
    name: str = "mesh"
    scene: object | None = field(default=None, repr=False)
    obj: object | None = field(default=None, repr=False)

    @property
    def num_faces(self) -> int:
        return int(self.faces.shape[0])

    @property
    def has_complete_uv(self) -> bool:
        return self.uv is not None and bool(np.isfinite(self.uv).all())

    @property
    def textured(self) -> bool:
        return any(m.image is not None for m in self.materials)

    def face_areas(self) -> np.ndarray:
        """(F,) triangle areas in input units."""
        tri = self.vertices[self.faces]
        return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)

    def valid_faces(self) -> np.ndarray:
        """(F,) bool: faces with three distinct vertices and a non-negligible area (rendered ones)."""
        f = self.faces
        distinct = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
        used = self.vertices[np.unique(f)]
        diag = float(np.linalg.norm(used.max(0) - used.min(0)))
        return distinct & (self.face_areas() > 1e-12 * diag * diag)

    def normalization(self) -> tuple[np.ndarray, float]:
        """(center (3,), scale): ``(v - center) * scale`` is centered with a unit bounding sphere."""
        used = self.vertices[np.unique(self.faces)]
        center = 0.5 * (used.min(0) + used.max(0))
        radius = float(np.linalg.norm(used - center, axis=1).max())
        return center, 1.0 / radius

    def normalized_vertices(self) -> np.ndarray:
        """(V, 3) float32 vertices of the normalized copy that rendering works on."""
        center, scale = self.normalization()
        return ((self.vertices - center) * scale).astype(np.float32)

    def with_uv(self, uv: np.ndarray, vertex_map: np.ndarray, faces: np.ndarray) -> Mesh:
        """A copy with new per-vertex UVs; ``vertex_map`` (V',) picks each new vertex's source vertex."""
        return Mesh(
            vertices=self.vertices[vertex_map],
            faces=faces.astype(np.int64),
            uv=uv.astype(np.float64),
            face_material=self.face_material,
            materials=self.materials,
            source_format=self.source_format,
            name=self.name,
            scene=self.scene,
            obj=self.obj,
        )

    def with_texture(self, image: np.ndarray, name: str = "texture") -> Mesh:
        """A copy whose every face uses one material with ``image`` (H, W, 3|4 uint8)."""
        return Mesh(
            vertices=self.vertices,
            faces=self.faces,
            uv=self.uv,
            face_material=np.zeros(self.num_faces, dtype=np.int64),
            materials=(Material(name=name, image=as_rgba(image)),),
            source_format=self.source_format,
            name=self.name,
            scene=self.scene,
            obj=self.obj,
        )


# --------------------------------------------------------------------------------------------------
# format sniffing


def as_rgba(image) -> np.ndarray:
    """Any PIL image or (H, W, C) array as (H, W, 4) uint8."""
    from PIL import Image

    if isinstance(image, np.ndarray):
        arr = image
        if arr.dtype != np.uint8:
            arr = np.clip(np.round(arr * 255.0), 0, 255).astype(np.uint8)
        if arr.ndim == 2:
            arr = np.repeat(arr[..., None], 3, axis=2)
        if arr.shape[2] == 3:
            arr = np.concatenate([arr, np.full(arr.shape[:2] + (1,), 255, np.uint8)], axis=2)
        return np.ascontiguousarray(arr)
    if not isinstance(image, Image.Image):
        image = Image.open(io.BytesIO(image))
    return np.asarray(image.convert("RGBA"), dtype=np.uint8).copy()


def _color(value, default=(1.0, 1.0, 1.0, 1.0)) -> tuple[float, float, float, float]:
    if value is None:
        return default
    arr = np.asarray(value, dtype=np.float64).reshape(-1)
    if arr.size == 3:
        arr = np.append(arr, 1.0 if arr.max() <= 1.0 else 255.0)
    if np.asarray(value).dtype == np.uint8 or arr.max() > 1.0:
        arr = arr / 255.0
    return tuple(float(x) for x in np.clip(arr[:4], 0.0, 1.0))  # type: ignore[return-value]


def material_of(visual, fallback_name: str) -> Material:
    material = getattr(visual, "material", None)
    name = getattr(material, "name", None) or fallback_name
    if material is None:
        main = getattr(visual, "main_color", None)
        return Material(name=name, base_color=_color(main))
    if hasattr(material, "baseColorTexture") or hasattr(material, "baseColorFactor"):
        image, factor = material.baseColorTexture, material.baseColorFactor
    else:
        image, factor = getattr(material, "image", None), getattr(material, "diffuse", None)
    base = _color(factor)
    if image is None:
        return Material(name=name, base_color=base)
    rgba = as_rgba(image)
    flat = rgba.reshape(-1, 4)
    if (flat == flat[0]).all():
        # a uniform image (trimesh's placeholder for UVs without a material, or a real flat colour)
        colour = flat[0].astype(np.float64) / 255.0
        return Material(name=name, base_color=tuple(float(a * b) for a, b in zip(base, colour)))
    return Material(name=name, base_color=base, image=rgba)
