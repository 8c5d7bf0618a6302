"""Stage 1, load: read a mesh file (or a .zip bundle) into one flat, validated :class:`Mesh`.

OBJ (+MTL and textures), GLB/glTF, PLY, STL and OFF go through trimesh. Scenes are flattened with their
node transforms (instances become copies). Resource lookups never leave the file's own directory.
"""

from __future__ import annotations

import io
import os
import re
import stat
import tempfile
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

import numpy as np

from engine.errors import MeshError, UnsafePathError

MESH_EXTENSIONS = {".obj": "obj", ".glb": "glb", ".gltf": "gltf", ".ply": "ply", ".stl": "stl", ".off": "off"}
FORMATS = ("obj", "glb", "gltf", "ply", "stl", "off", "zip")


@dataclass(frozen=True)
class MeshLimits:
    """Input limits; the service fills them from its settings."""

    max_bytes: int = 256 * 1024 * 1024
    max_faces: int = 500_000
    max_bundle_bytes: int = 512 * 1024 * 1024
    max_bundle_members: int = 256
    max_image_pixels: int = 64 * 1024 * 1024  # one decoded texture (8192 x 8192)
    max_placements: int = 20_000  # glTF primitives placed by all nodes together (each costs a copy)
    textures: bool = True  # False: geometry only (the API's validation decodes no image)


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
    ``materials``. scene: for a binary glTF, the :class:`engine.scene.SceneMap` from each face back to
    its primitive (face order is kept by every copy below), else None. obj: for an OBJ, the
    :class:`engine.obj.ObjLayout` of its objects, groups and MTL blocks by face, else None.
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
            materials=(Material(name=name, image=_rgba(image)),),
            source_format=self.source_format,
            name=self.name,
            scene=self.scene,
            obj=self.obj,
        )


# --------------------------------------------------------------------------------------------------
# format sniffing


_OBJ_LINE = re.compile(rb"^\s*v\s+[-+0-9.eE]", re.MULTILINE)


def sniff_format(head: bytes, size: int) -> str | None:
    """The format of a file from its first bytes (and its size, for binary STL), or None."""
    if head.startswith(b"glTF"):
        return "glb"
    if head.startswith(b"PK\x03\x04"):
        return "zip"
    if head.startswith(b"ply"):
        return "ply"
    if len(head) >= 84:
        count = int.from_bytes(head[80:84], "little")
        if count > 0 and 84 + 50 * count == size:
            return "stl"
    text = head.lstrip()
    if text.startswith(b"solid") and b"facet" in head:
        return "stl"
    if text.startswith(b"{") and b'"asset"' in head:
        return "gltf"
    if re.match(rb"^(#[^\n]*\n\s*)*[0-9]*OFF", text):
        return "off"
    if _OBJ_LINE.search(head):
        return "obj"
    return None


# --------------------------------------------------------------------------------------------------
# safe resource lookups


def check_relative_name(name: str) -> PurePosixPath:
    """A resource name as a safe relative path, or :class:`UnsafePathError`."""
    clean = name.replace("\\", "/")
    if not clean or clean.startswith("/") or re.match(r"^[A-Za-z]:", clean) or "\x00" in clean:
        raise UnsafePathError(f"resource path {name!r} is absolute; only paths inside the bundle are read")
    parts = PurePosixPath(clean).parts
    if any(part == ".." for part in parts):
        raise UnsafePathError(f"resource path {name!r} leaves the bundle; only paths inside it are read")
    return PurePosixPath(*[p for p in parts if p != "."])


class SafeResolver:
    """A trimesh resolver that reads only files below ``root`` and remembers what it refused."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root).resolve()
        self.refused: list[str] = []

    def get(self, name: str) -> bytes:
        try:
            rel = check_relative_name(name)
        except UnsafePathError:
            self.refused.append(name)
            raise
        target = (self.root / rel).resolve()
        if self.root not in target.parents and target != self.root:
            self.refused.append(name)
            raise UnsafePathError(f"resource path {name!r} leaves the bundle")
        return target.read_bytes()

    __getitem__ = get

    def keys(self):  # pragma: no cover - trimesh only calls this for some glTF fallbacks
        for path in self.root.rglob("*"):
            if path.is_file():
                yield str(path.relative_to(self.root))

    def namespaced(self, namespace: str) -> SafeResolver:
        child = SafeResolver(self.root / check_relative_name(namespace))
        child.refused = self.refused
        return child

    def write(self, name: str, data: bytes) -> None:
        raise UnsafePathError("the loader never writes resources")


def _extract_bundle(path: Path, dest: Path, limits: MeshLimits) -> Path:
    """Unpack a .zip bundle into ``dest`` (refusing unsafe members) and return its one mesh file."""
    try:
        archive = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as exc:
        raise MeshError(f"the zip bundle cannot be read: {exc}", code="parse_error") from exc
    meshes: list[Path] = []
    total = 0
    with archive:
        members = [m for m in archive.infolist() if not m.is_dir()]
        if len(members) > limits.max_bundle_members:
            raise MeshError(
                f"the bundle has {len(members)} files; at most {limits.max_bundle_members} are allowed",
                code="bundle_too_large",
            )
        for info in members:
            rel = check_relative_name(info.filename)
            if stat.S_ISLNK(info.external_attr >> 16):
                raise UnsafePathError(f"bundle member {info.filename!r} is a symbolic link")
            if not rel.parts or rel.parts[0] == "__MACOSX" or rel.name.startswith("._"):
                continue
            if rel.suffix.lower() == ".zip":
                raise MeshError(
                    f"bundle member {info.filename[:80]!r} is a zip; send one level of bundle",
                    code="nested_archive",
                )
            if len(info.filename) > 240 or any(len(part) > 200 for part in rel.parts):
                raise MeshError(
                    f"bundle member {info.filename[:80]!r}... has too long a name", code="parse_error"
                )
            target = dest / rel
            try:
                target.parent.mkdir(parents=True, exist_ok=True)
                out = open(target, "xb")  # noqa: SIM115 - closed below
            except OSError as exc:  # a member named like another member's folder, or twice
                raise MeshError(
                    f"bundle member {info.filename[:80]!r} conflicts with another member ({exc.strerror})",
                    code="parse_error",
                ) from exc
            try:
                with archive.open(info) as src, out:
                    while chunk := src.read(1 << 20):
                        total += len(chunk)
                        if total > limits.max_bundle_bytes:
                            raise MeshError(
                                f"the bundle unpacks to more than {limits.max_bundle_bytes} bytes",
                                code="file_too_large",
                            )
                        out.write(chunk)
            except (zipfile.BadZipFile, zlib.error, RuntimeError, NotImplementedError, EOFError) as exc:
                raise MeshError(
                    f"bundle member {info.filename!r} is damaged or uses an unsupported format: {exc}",
                    code="parse_error",
                ) from exc
            if rel.suffix.lower() in MESH_EXTENSIONS:
                meshes.append(target)
    if not meshes:
        raise MeshError("the bundle holds no mesh file (.obj, .glb, .gltf, .ply, .stl, .off)", code="no_mesh")
    if len(meshes) > 1:
        names = sorted(str(m.relative_to(dest)) for m in meshes)
        raise MeshError(f"the bundle holds several mesh files: {names}; send one", code="ambiguous_bundle")
    return meshes[0]


# --------------------------------------------------------------------------------------------------
# loading


def load_mesh(path: str | os.PathLike[str], *, limits: MeshLimits | None = None) -> Mesh:
    """Load, flatten and validate a mesh file or .zip bundle; raises :class:`MeshError` with a code."""
    limits = limits or MeshLimits()
    path = Path(path)
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise MeshError(f"cannot read {path.name!r}: {exc.strerror}", code="unreadable") from exc
    if size == 0:
        raise MeshError("the file is empty", code="empty_file")
    if size > limits.max_bytes:
        raise MeshError(f"the file has {size} bytes; the limit is {limits.max_bytes}", code="file_too_large")
    with open(path, "rb") as fh:
        head = fh.read(4096)
    fmt = sniff_format(head, size)
    if fmt is None:
        raise MeshError(
            f"unknown mesh format for {path.name!r}: expected one of {', '.join(FORMATS)}",
            code="unknown_format",
        )
    if fmt == "zip":
        with tempfile.TemporaryDirectory(prefix="meshtex-bundle-") as tmp:
            inner = _extract_bundle(path, Path(tmp), limits)
            with open(inner, "rb") as fh:
                if sniff_format(fh.read(4096), inner.stat().st_size) == "zip":
                    raise MeshError(
                        "the bundle's mesh file is itself a zip; send one level of bundle",
                        code="nested_archive",
                    )
            mesh = load_mesh(inner, limits=limits)
        return Mesh(
            mesh.vertices,
            mesh.faces,
            mesh.uv,
            mesh.face_material,
            mesh.materials,
            mesh.source_format,
            path.stem,
            scene=mesh.scene,
            obj=mesh.obj,
        )
    return _load_single(path, fmt, limits)


# required glTF extensions whose content the loader reads right or may ignore (materials, lights);
# any other required one (Draco, meshopt, quantized or basisu data) would be read wrong
READABLE_REQUIRED_EXTENSIONS = ("KHR_materials_", "KHR_lights_punctual", "KHR_texture_transform")


def gltf_json(path: Path, fmt: str) -> dict:
    """The JSON document of a .gltf or .glb file (a .glb's first chunk), or MeshError(parse_error)."""
    import json
    import struct

    try:
        with open(path, "rb") as fh:
            if fmt == "gltf":
                return json.loads(fh.read())
            magic, _version, _length = struct.unpack("<4sII", fh.read(12))
            chunk_length, chunk_type = struct.unpack("<II", fh.read(8))
            if magic != b"glTF" or chunk_type != 0x4E4F534A or chunk_length > path.stat().st_size:
                raise ValueError("not a binary glTF with a JSON chunk first")
            return json.loads(fh.read(chunk_length))
    except (OSError, ValueError, struct.error) as exc:
        raise MeshError(f"the {fmt} file cannot be parsed: {exc}", code="parse_error") from exc


def check_gltf_extensions(doc: dict) -> None:
    """Refuse a glTF that requires an extension the loader cannot read (``unsupported_extension``)."""
    required = doc.get("extensionsRequired") or []
    bad = [str(e) for e in required if not str(e).startswith(READABLE_REQUIRED_EXTENSIONS)]
    if bad:
        raise MeshError(
            f"the glTF requires extensions meshtex cannot read: {', '.join(bad)}; decompress or "
            "re-export it without them (e.g. gltf-transform's 'copy' command writes plain buffers)",
            code="unsupported_extension",
        )


def _load_single(path: Path, fmt: str, limits: MeshLimits) -> Mesh:
    import trimesh

    if fmt in ("glb", "gltf"):
        check_gltf_extensions(gltf_json(path, fmt))
    if fmt in ("glb", "gltf"):  # read as a scene, so that the output can be an edit of this document
        from engine.gltf_io import gltf_as_glb
        from engine.scene import load_glb_scene

        try:
            packed = gltf_as_glb(path.read_bytes(), SafeResolver(path.parent)) if fmt == "gltf" else None
            mesh = load_glb_scene(path, data=packed, limits=limits)
        except MemoryError as exc:
            raise MeshError("the mesh is too large to load", code="file_too_large") from exc
        validate_mesh(mesh, limits)
        return mesh
    resolver = SafeResolver(path.parent)
    if fmt == "obj":  # read with its objects, groups and material slots in file order
        from engine.obj import load_obj

        try:
            mesh = load_obj(path, resolver, path.stem, limits=limits)
        except MemoryError as exc:
            raise MeshError("the mesh is too large to load", code="file_too_large") from exc
        if resolver.refused:
            raise UnsafePathError(
                f"resource path {resolver.refused[0]!r} points outside the bundle; it was not read"
            )
        validate_mesh(mesh, limits)
        return mesh
    try:
        with open(path, "rb") as fh:
            loaded = trimesh.load(fh, file_type=fmt, resolver=resolver, process=False, skip_materials=False)
    except UnsafePathError:
        raise
    except MemoryError as exc:
        raise MeshError("the mesh is too large to load", code="file_too_large") from exc
    except Exception as exc:  # trimesh raises many types on corrupt input
        if resolver.refused:
            raise UnsafePathError(f"resource path {resolver.refused[0]!r} leaves the bundle") from exc
        raise MeshError(f"the {fmt} file cannot be parsed: {exc}", code="parse_error") from exc
    if resolver.refused:
        raise UnsafePathError(
            f"resource path {resolver.refused[0]!r} points outside the bundle; it was not read"
        )
    mesh = _flatten(loaded, fmt, path.stem)
    validate_mesh(mesh, limits)
    return mesh


def _flatten(loaded, fmt: str, name: str) -> Mesh:
    import trimesh

    parts: list[tuple[np.ndarray, trimesh.Trimesh]] = []
    if isinstance(loaded, trimesh.Trimesh):
        parts.append((np.eye(4), loaded))
    elif isinstance(loaded, trimesh.Scene):
        for node in loaded.graph.nodes_geometry:
            transform, geom_name = loaded.graph[node]
            geom = loaded.geometry.get(geom_name)
            if isinstance(geom, trimesh.Trimesh) and len(geom.faces):
                parts.append((np.asarray(transform, dtype=np.float64), geom))
    parts = [(t, g) for t, g in parts if len(g.faces)]
    if not parts:
        raise MeshError("the file has no triangle faces (a point cloud or lines?)", code="no_faces")

    materials: list[Material] = []
    material_ids: dict[int, int] = {}
    verts, faces, uvs, face_mat = [], [], [], []
    any_uv = False
    offset = 0
    for transform, geom in parts:
        v = np.asarray(geom.vertices, dtype=np.float64)
        v = v @ transform[:3, :3].T + transform[:3, 3]
        f = np.asarray(geom.faces, dtype=np.int64)
        uv = getattr(geom.visual, "uv", None)
        if uv is not None and len(uv) == len(v):
            uv = np.asarray(uv, dtype=np.float64)
            any_uv = True
        else:
            uv = np.full((len(v), 2), np.nan)
        key = id(getattr(geom.visual, "material", None) or geom.visual)
        if key not in material_ids:
            material_ids[key] = len(materials)
            materials.append(_material_of(geom.visual, f"material_{len(materials)}"))
        verts.append(v)
        faces.append(f + offset)
        uvs.append(uv)
        face_mat.append(np.full(len(f), material_ids[key], dtype=np.int64))
        offset += len(v)
    return Mesh(
        vertices=np.concatenate(verts),
        faces=np.concatenate(faces),
        uv=np.concatenate(uvs) if any_uv else None,
        face_material=np.concatenate(face_mat),
        materials=tuple(materials),
        source_format=fmt,
        name=name,
    )


def _rgba(image) -> np.ndarray:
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


def _material_of(visual, fallback_name: str) -> Material:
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
    rgba = _rgba(image)
    flat = rgba.reshape(-1, 4)
    if (flat == flat[0]).all():
        # a uniform image (trimesh's placeholder for UVs without a material, or a real flat colour)
        colour = flat[0].astype(np.float64) / 255.0
        return Material(name=name, base_color=tuple(float(a * b) for a, b in zip(base, colour)))
    return Material(name=name, base_color=base, image=rgba)


def validate_mesh(mesh: Mesh, limits: MeshLimits) -> None:
    """Raise :class:`MeshError` when the mesh cannot be textured; see the codes below."""
    if mesh.num_faces == 0:
        raise MeshError("the mesh has no faces", code="no_faces")
    if mesh.num_faces > limits.max_faces:
        raise MeshError(
            f"the mesh has {mesh.num_faces} faces; the limit is {limits.max_faces}", code="too_many_faces"
        )
    if mesh.faces.min() < 0 or mesh.faces.max() >= len(mesh.vertices):
        raise MeshError("a face refers to a vertex that does not exist", code="parse_error")
    used = mesh.vertices[np.unique(mesh.faces)]
    if not np.isfinite(used).all():
        raise MeshError("the mesh has non-finite (NaN or infinite) coordinates", code="non_finite")
    if not mesh.valid_faces().any():
        raise MeshError("every face of the mesh has zero area", code="zero_area")
