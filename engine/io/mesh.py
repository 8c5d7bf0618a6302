"""Stage 1, load: read a mesh file (or a .zip bundle) into one flat, validated :class:`Mesh`.

OBJ (+MTL and textures), GLB/glTF, PLY, STL and OFF go through trimesh. Scenes are flattened with their
node transforms (instances become copies). Resource lookups never leave the file's own directory.
"""

from __future__ import annotations

import dataclasses
import io
import os
import re
import stat
import tempfile
import zipfile
import zlib
from pathlib import Path, PurePosixPath

import numpy as np

from engine.errors import MeshError, UnsafePathError
from engine.meshdata import Material, Mesh, MeshLimits, material_of
from engine.scratch import scratch_prefix

MESH_EXTENSIONS = {".obj": "obj", ".glb": "glb", ".gltf": "gltf", ".ply": "ply", ".stl": "stl", ".off": "off"}
FORMATS = ("obj", "glb", "gltf", "ply", "stl", "off", "zip")

_OBJ_LINE = re.compile(rb"^\s*(v|vt|vn|f|o|g|usemtl|mtllib)[ \t]", re.MULTILINE)
# a glTF document's own top-level keys, in any order and spacing
_GLTF_KEY = re.compile(rb'"(asset|accessors|bufferViews|buffers|meshes|nodes|scenes|materials)"\s*:')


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
        if 84 + 50 * count == size:  # a binary STL (with no triangles at all, when count is 0)
            return "stl"
    text = head.lstrip()
    if text.startswith(b"solid") and (b"facet" in head or b"endsolid" in head):
        return "stl"
    if text.startswith(b"{") and _GLTF_KEY.search(head):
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


class NoFiles(SafeResolver):
    """The resolver of a lone uploaded file: it reads nothing (a glTF's ``data:`` URIs need none), so
    a name in the file can never reach what lies beside the upload, nor say anything about it."""

    def __init__(self) -> None:
        self.root = Path("/nonexistent")
        self.refused = []

    def get(self, name: str) -> bytes:
        check_relative_name(name)
        raise FileNotFoundError(name)

    __getitem__ = get

    def keys(self):  # pragma: no cover - trimesh only calls this for some glTF fallbacks
        return iter(())

    def namespaced(self, namespace: str) -> SafeResolver:
        return self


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
        declared = sum(max(0, m.file_size) for m in members)
        if declared > limits.bundle_bytes:  # the central directory's word, before anything is inflated
            raise MeshError(
                f"the bundle declares {declared} bytes unpacked; the limit is {limits.bundle_bytes}",
                code="file_too_large",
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
                        if total > limits.bundle_bytes:  # a member that lied about its size
                            raise MeshError(
                                f"the bundle unpacks to more than {limits.bundle_bytes} bytes",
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
    if size == 0 or (size <= 4096 and not path.read_bytes().strip()):
        raise MeshError("the file is empty: it has no faces", code="no_faces")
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
        with tempfile.TemporaryDirectory(prefix=scratch_prefix("bundle")) as tmp:
            inner = _extract_bundle(path, Path(tmp), limits)
            with open(inner, "rb") as fh:
                if sniff_format(fh.read(4096), inner.stat().st_size) == "zip":
                    raise MeshError(
                        "the bundle's mesh file is itself a zip; send one level of bundle",
                        code="nested_archive",
                    )
            # the bundle's folder is this call's own: its members may name one another
            mesh = load_mesh(inner, limits=dataclasses.replace(limits, side_files=True))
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


class PixelChecked:
    """A resolver whose image files are refused above the pixel cap before anything decodes them
    (trimesh decodes a PLY's ``comment TextureFile`` itself), and not read at all when ``limits``
    wants geometry only."""

    def __init__(self, resolver: SafeResolver, limits: MeshLimits) -> None:
        self.resolver, self.limits = resolver, limits
        self.refusal: MeshError | None = None  # trimesh swallows what a resolver raises: kept here

    def get(self, name: str) -> bytes:
        data = self.resolver.get(name)
        from PIL import Image, UnidentifiedImageError

        from engine.io.obj import check_pixels

        try:
            with Image.open(io.BytesIO(data)) as im:  # the header only
                size = im.size
        except (UnidentifiedImageError, OSError, ValueError):
            return data  # not an image
        if not self.limits.textures:
            raise FileNotFoundError(name)  # geometry only: the texture is left unread
        try:
            check_pixels(size, self.limits.max_image_pixels, f"texture {name[:80]!r}")
        except MeshError as exc:
            self.refusal = self.refusal or exc
            raise
        return data

    __getitem__ = get

    def __getattr__(self, attr: str):
        return getattr(self.resolver, attr)


def side_files(path: Path, limits: MeshLimits) -> SafeResolver:
    """What a file's relative names may read: the folder it lies in, or nothing for an upload."""
    return SafeResolver(path.parent) if limits.side_files else NoFiles()


def _load_single(path: Path, fmt: str, limits: MeshLimits) -> Mesh:
    import trimesh

    if fmt in ("glb", "gltf"):
        check_gltf_extensions(gltf_json(path, fmt))
    if fmt in ("glb", "gltf"):  # read as a scene, so that the output can be an edit of this document
        from engine.io.gltf_io import gltf_as_glb
        from engine.io.scene import load_glb_scene

        try:
            packed = gltf_as_glb(path.read_bytes(), side_files(path, limits)) if fmt == "gltf" else None
            mesh = load_glb_scene(path, data=packed, limits=limits)
        except MemoryError as exc:
            raise MeshError("the mesh is too large to load", code="file_too_large") from exc
        validate_mesh(mesh, limits)
        return mesh
    resolver = side_files(path, limits)
    if fmt == "obj":  # read with its objects, groups and material slots in file order
        from engine.io.obj import load_obj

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
            checked = PixelChecked(resolver, limits)  # a PLY's TextureFile: its size checked first
            loaded = trimesh.load(fh, file_type=fmt, resolver=checked, process=False, skip_materials=False)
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
    if checked.refusal is not None:
        raise checked.refusal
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
            materials.append(material_of(geom.visual, f"material_{len(materials)}"))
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
    layers = surface_layers(mesh)
    if layers > MAX_SURFACE_LAYERS:
        raise MeshError(
            f"the mesh's surface is {layers:.0f} times the area of its bounding sphere (at most "
            f"{MAX_SURFACE_LAYERS:.0f}): faces stacked over one another, which every view would draw "
            "that many times over",
            code="too_much_overdraw",
        )


# a normalized mesh's area over its bounding sphere's (4 pi): a sphere is 1, a rough scan 2 or 3, layered
# hair cards tens; stacked copies of a face reach thousands (each view then draws every pixel that often)
MAX_SURFACE_LAYERS = 64.0


def surface_layers(mesh: Mesh) -> float:
    """The area of the normalized mesh (the one the views draw) in units of its bounding sphere's."""
    _, scale = mesh.normalization()
    return float(mesh.face_areas().sum()) * scale * scale / (4.0 * np.pi)


def material_choices(mesh: Mesh) -> list[tuple[int, str]]:
    """What a ``materials`` selection may name, as (index, name): a glTF scene's materials that its
    primitives use (glTF material indices), else the mesh's slots (an OBJ's ``usemtl`` order)."""
    if mesh.scene is not None:
        return [(m, str(mesh.scene.material_names.get(m, ""))) for m in mesh.scene.materials]
    return [(i, m.name) for i, m in enumerate(mesh.materials)]


def select_materials(choices: list[tuple[int, str]], selection) -> set[int]:
    """The material indices a ``materials`` selection (names or indices) picks from ``choices``.
    Raises :class:`MaterialSelectionError`: ``unknown_material`` naming what the mesh has."""
    from engine.errors import MaterialSelectionError

    by_name: dict[str, set[int]] = {}
    for index, name in choices:
        by_name.setdefault(name, set()).add(index)  # a name several materials share picks them all
    indices = {index for index, _ in choices}
    picked, unknown = set(), []
    for item in selection:
        if isinstance(item, int) and not isinstance(item, bool) and item in indices:
            picked.add(item)
        elif isinstance(item, str) and item in by_name:
            picked |= by_name[item]
        else:
            unknown.append(item)
    if unknown:
        listed = ", ".join(f"{i}: {n!r}" for i, n in choices) or "none"
        raise MaterialSelectionError(
            f"materials names {unknown!r}, which the mesh does not have; it has {listed}",
            choices=choices,
        )
    return picked
