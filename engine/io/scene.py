"""glTF scenes kept as scenes: read a binary glTF's document (pygltflib), flatten its node hierarchy into
the world-space :class:`~engine.io.mesh.Mesh` that rendering works on, and remember where every flattened
face came from, so that the bake can write each material's own texture in its primitives' own UVs and
the export can hand back the input document with only the base colour textures replaced.
"""

from __future__ import annotations

import hashlib
import io
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from engine.errors import MeshError
from engine.io.obj import DecodedImages

COMPONENTS = {
    5120: np.int8,
    5121: np.uint8,
    5122: np.int16,
    5123: np.uint16,
    5125: np.uint32,
    5126: np.float32,
}
WIDTHS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
TRIANGLES, TRIANGLE_STRIP, TRIANGLE_FAN = 4, 5, 6


@dataclass(frozen=True)
class Primitive:
    """One glTF primitive as the flattened mesh holds it.

    mesh, index: its glTF mesh and position in that mesh's primitives. material: its glTF material
    (None: the default material). texcoord: the TEXCOORD set its base colour uses (the material's
    ``texCoord``, else 0), or None when the primitive has no such set. faces: its triangle count.
    texcoord_sets: how many TEXCOORD_n sets it has (n = 0, 1, ...).
    """

    mesh: int
    index: int
    material: int | None
    texcoord: int | None
    faces: int
    texcoord_sets: int = 0


@dataclass(frozen=True)
class Instance:
    """One placement of a primitive in the flattened mesh: glTF ``node``, ``primitive`` (index into
    :attr:`SceneMap.primitives`), its vertices ``vertex_start : vertex_start + vertex_count`` (the
    primitive's accessor order) and faces ``face_start : face_start + face_count`` (its triangle
    order); ``flipped``: a mirroring transform reversed each triangle's winding."""

    node: int
    primitive: int
    vertex_start: int
    vertex_count: int
    face_start: int
    face_count: int
    flipped: bool


@dataclass(frozen=True)
class SceneMap:
    """Where each face of a flattened glTF scene came from.

    primitives: the scene's primitives (each stored once, however many nodes use its mesh).
    face_primitive: (F,) int64 index into ``primitives``. face_node: (F,) int64 glTF node of the
    instance. source: the input file's bytes (the export edits this document).
    """

    primitives: tuple[Primitive, ...]
    face_primitive: np.ndarray
    face_node: np.ndarray
    source: bytes = field(repr=False)
    material_names: dict = field(default_factory=dict)
    instances: tuple[Instance, ...] = ()

    def material_faces(self, material: int) -> np.ndarray:
        """(F,) bool: the flattened faces whose primitive uses glTF material ``material``."""
        uses = np.array([p.material == material for p in self.primitives], dtype=bool)
        return uses[self.face_primitive]

    def instances_of(self, primitive: int) -> tuple[Instance, ...]:
        """The placements of ``primitive`` in face order (an index built once: a scene of many
        primitives and instances is not scanned once a primitive)."""
        index = self.__dict__.get("_by_primitive")
        if index is None:
            grouped: dict[int, list[Instance]] = {}
            for inst in self.instances:
                grouped.setdefault(inst.primitive, []).append(inst)
            index = {k: tuple(v) for k, v in grouped.items()}
            object.__setattr__(self, "_by_primitive", index)  # a cache: the map itself stays frozen
        return index.get(primitive, ())

    def first_instance(self, primitive: int) -> Instance | None:
        """The first placement of ``primitive`` in face order (None: no node uses it)."""
        found = self.instances_of(primitive)
        return found[0] if found else None

    @property
    def materials(self) -> list[int]:
        """The glTF materials the scene's primitives use, in order."""
        return sorted({p.material for p in self.primitives if p.material is not None})


def glb_parts(data: bytes) -> tuple[bytes, bytes]:
    """(JSON chunk, BIN chunk or b"") of a binary glTF."""
    if len(data) < 20 or data[:4] != b"glTF":
        raise MeshError("not a binary glTF file", code="parse_error")
    offset, json_chunk, bin_chunk = 12, b"", b""
    while offset + 8 <= len(data):
        length, kind = struct.unpack_from("<II", data, offset)
        chunk = data[offset + 8 : offset + 8 + length]
        if kind == 0x4E4F534A and not json_chunk:
            json_chunk = chunk
        elif kind == 0x004E4942 and not bin_chunk:
            bin_chunk = chunk
        offset += 8 + length
    if not json_chunk:
        raise MeshError("the binary glTF has no JSON chunk", code="parse_error")
    return json_chunk, bin_chunk


MAX_STRIDE = 252  # glTF 2.0: a bufferView's byteStride is a multiple of 4 in [4, 252]


def _int_field(value, what: str, *, low: int = 0) -> int:
    """A count, offset or length from the JSON: an integer >= ``low``, else a parse error naming it."""
    if value is None:
        return low
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise MeshError(f"{what} must be an integer >= {low}, got {value!r:.40}", code="parse_error")
    return value


def _buffer_view(doc, blob: bytes, index: int) -> tuple[bytes, int | None]:
    """The bytes of bufferView ``index`` and its stride, checked against the glTF rules first: the
    view lies inside the binary chunk, and a stride is a multiple of 4 in [4, 252]."""
    if isinstance(index, bool) or not isinstance(index, int) or not 0 <= index < len(doc.bufferViews or []):
        raise MeshError(f"bufferView {index!r:.20} does not exist", code="parse_error")
    view = doc.bufferViews[index]
    if view.buffer != 0 or (doc.buffers[0].uri or None) is not None:
        raise MeshError(
            "the glTF refers to an external buffer; upload a .glb or a .zip bundle", code="parse_error"
        )
    start = _int_field(view.byteOffset, f"bufferView {index} byteOffset")
    length = _int_field(view.byteLength, f"bufferView {index} byteLength", low=1)
    if start + length > len(blob):
        raise MeshError(
            f"bufferView {index} ends at byte {start + length}, past the {len(blob)}-byte buffer",
            code="parse_error",
        )
    stride = view.byteStride
    if stride is not None:
        stride = _int_field(stride, f"bufferView {index} byteStride", low=4)
        if stride > MAX_STRIDE or stride % 4:
            raise MeshError(
                f"bufferView {index} byteStride must be a multiple of 4 in [4, {MAX_STRIDE}], got {stride}",
                code="parse_error",
            )
    return blob[start : start + length], stride


def read_accessor(doc, blob: bytes, index: int, *, raw: bool = False) -> np.ndarray:
    """An accessor's elements as a (count, width) array: normalized integers scaled to [0, 1] / [-1, 1],
    or with ``raw`` in the accessor's own component type. Its count, offset and stride are checked
    against the glTF rules (and its last element against the end of its view) before a byte is read."""
    if isinstance(index, bool) or not isinstance(index, int) or not 0 <= index < len(doc.accessors or []):
        raise MeshError(f"accessor {index!r:.20} does not exist", code="parse_error")
    acc = doc.accessors[index]
    if acc.sparse is not None:
        raise MeshError("sparse glTF accessors are not supported", code="unsupported_extension")
    if acc.componentType not in COMPONENTS or acc.type not in WIDTHS:
        raise MeshError(f"accessor {index} has an unknown component type or type", code="parse_error")
    dtype = np.dtype(COMPONENTS[acc.componentType]).newbyteorder("<")
    width = WIDTHS[acc.type]
    count = _int_field(acc.count, f"accessor {index} count", low=1)
    if acc.bufferView is None:
        if count * width > 2**28:
            raise MeshError(f"accessor {index} declares {count} zero elements", code="parse_error")
        return np.zeros((count, width), dtype=dtype if raw else np.float64)
    data, stride = _buffer_view(doc, blob, acc.bufferView)
    item = dtype.itemsize * width
    if stride is not None and stride < item:
        raise MeshError(
            f"accessor {index}: its view's byteStride {stride} is less than its {item}-byte element",
            code="parse_error",
        )
    stride = stride or item
    start = _int_field(acc.byteOffset, f"accessor {index} byteOffset")
    if start % dtype.itemsize:
        raise MeshError(
            f"accessor {index} byteOffset {start} is not a multiple of its component size", code="parse_error"
        )
    end = start + stride * (count - 1) + item  # the last element's end
    if end > len(data):
        raise MeshError(
            f"accessor {index} reads to byte {end} of its {len(data)}-byte buffer view", code="parse_error"
        )
    octets = np.frombuffer(data, dtype=np.uint8, count=end - start, offset=start)
    if stride == item:
        rows = octets.reshape(count, item)
    else:  # pad the last element's stride, then every element is one row of ``stride`` bytes
        padded = np.concatenate([octets, np.zeros(stride - item, np.uint8)])
        rows = padded.reshape(count, stride)[:, :item]
    out = np.ascontiguousarray(rows).view(dtype).reshape(count, width)
    if acc.normalized and dtype.kind in "iu" and not raw:
        out = np.maximum(out / float(np.iinfo(dtype).max), -1.0)
    return out


GLTF_ARRAYS = (
    "nodes",
    "meshes",
    "accessors",
    "bufferViews",
    "buffers",
    "materials",
    "textures",
    "images",
    "samplers",
    "scenes",
    "skins",
    "animations",
    "cameras",
)


# arrays inside the top-level entries that pygltflib builds and the readers walk: (outer, inner)
NESTED_ARRAYS = (
    ("animations", "channels"),
    ("animations", "samplers"),
    ("skins", "joints"),
    ("nodes", "children"),
    ("scenes", "nodes"),
)


def check_gltf_sizes(json_chunk: bytes, max_entries: int, max_materials: int | None = None) -> None:
    """Count each top-level array of the glTF JSON (and each mesh's primitives) on the plain
    ``json.loads`` result, before the document model is built: building it costs time per entry.
    ``max_materials``: the materials a file may have (``too_many_materials``)."""
    from engine.io.gltf_io import json_object
    from engine.io.obj import too_many_materials

    raw = json_object(json_chunk, "glb file")
    materials = raw.get("materials")
    if max_materials is not None and isinstance(materials, list) and len(materials) > max_materials:
        raise too_many_materials(len(materials), max_materials)
    for key in GLTF_ARRAYS:
        value = raw.get(key)
        if value is not None and not isinstance(value, list):
            raise MeshError(f"the glTF's {key} is not an array", code="parse_error")
        if value is not None and len(value) > max_entries:
            raise MeshError(
                f"the glTF has {len(value)} {key}, more than the {max_entries} allowed "
                "(MESHTEX_MAX_GLTF_ENTRIES)",
                code="too_many_parts",
            )
    for outer, inner in NESTED_ARRAYS:  # what the readers walk inside the entries, counted too
        count = sum(
            len(e[inner]) if isinstance(e, dict) and isinstance(e.get(inner), list) else 0
            for e in (raw.get(outer) if isinstance(raw.get(outer), list) else [])
        )
        if count > max_entries:
            raise MeshError(
                f"the glTF's {outer} hold {count} {inner} in all, more than the {max_entries} allowed "
                "(MESHTEX_MAX_GLTF_ENTRIES)",
                code="too_many_parts",
            )
    primitives = sum(
        len(m.get("primitives") or []) if isinstance(m, dict) and isinstance(m.get("primitives"), list) else 0
        for m in raw.get("meshes") or []
    )
    if primitives > max_entries:
        raise MeshError(
            f"the glTF has {primitives} mesh primitives, more than the {max_entries} allowed "
            "(MESHTEX_MAX_GLTF_ENTRIES)",
            code="too_many_parts",
        )


def check_node_forest(doc, roots) -> None:
    """glTF requires the node hierarchy to be disjoint trees: every child index in range, no node with
    two parents, no cycle, and the scene's roots are nodes that no node has as a child. Checked before
    the walk, so a walk visits each node at most once (a node graph that reuses nodes would otherwise
    cost 2^depth visits)."""
    nodes = doc.nodes or []
    parent: dict[int, int] = {}
    for i, node in enumerate(nodes):
        for c in node.children or []:
            if isinstance(c, bool) or not isinstance(c, int) or not 0 <= c < len(nodes):
                raise MeshError(f"node {i} has a child {c!r:.20} that is not a node", code="parse_error")
            if c == i:
                raise MeshError(f"node {i} is its own child", code="parse_error")
            if c in parent:
                raise MeshError(
                    f"node {c} has two parents (nodes {parent[c]} and {i}); glTF nodes form trees",
                    code="parse_error",
                )
            parent[c] = i
    seen_roots: set[int] = set()
    for r in roots:
        if isinstance(r, bool) or not isinstance(r, int) or not 0 <= r < len(nodes):
            raise MeshError(f"the scene names node {r!r:.20}, which does not exist", code="parse_error")
        if r in parent or r in seen_roots:
            raise MeshError(f"the scene's root node {r} is also a child or listed twice", code="parse_error")
        seen_roots.add(r)
    # with one parent each, the nodes that no walk down from a parentless node reaches lie on a cycle
    reached = [i for i in range(len(nodes)) if i not in parent]
    seen = set(reached)
    while reached:
        for c in nodes[reached.pop()].children or []:
            if c not in seen:
                seen.add(c)
                reached.append(c)
    if len(seen) < len(nodes):
        cyclic = min(set(range(len(nodes))) - seen)
        raise MeshError(f"the glTF node hierarchy has a cycle through node {cyclic}", code="parse_error")


def local_matrix(node) -> np.ndarray:
    if node.matrix is not None:
        return np.asarray(node.matrix, dtype=np.float64).reshape(4, 4).T  # column-major in glTF
    t = np.asarray(node.translation or (0.0, 0.0, 0.0), dtype=np.float64)
    x, y, z, w = (float(a) for a in (node.rotation or (0.0, 0.0, 0.0, 1.0)))
    s = np.asarray(node.scale or (1.0, 1.0, 1.0), dtype=np.float64)
    r = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
    m = np.eye(4)
    m[:3, :3] = r * s[None, :]
    m[:3, 3] = t
    return m


def triangle_list(indices: np.ndarray, mode: int) -> np.ndarray:
    if mode == TRIANGLES:
        return indices[: len(indices) // 3 * 3].reshape(-1, 3)
    if mode == TRIANGLE_STRIP and len(indices) >= 3:
        tri = np.stack([indices[:-2], indices[1:-1], indices[2:]], axis=1)
        tri[1::2] = tri[1::2][:, [1, 0, 2]]  # every other triangle flips to keep the winding
        return tri
    if mode == TRIANGLE_FAN and len(indices) >= 3:
        return np.stack([np.full(len(indices) - 2, indices[0]), indices[1:-1], indices[2:]], axis=1)
    return np.zeros((0, 3), dtype=np.int64)


def _texcoord_set(doc, material: int | None) -> int:
    if material is None:
        return 0
    pbr = doc.materials[material].pbrMetallicRoughness
    info = pbr.baseColorTexture if pbr is not None else None
    return int(info.texCoord or 0) if info is not None else 0


def _base_color(doc, blob: bytes, material: int | None, name: str, images: DecodedImages, limits):
    """The material's base colour; ``images`` (:class:`engine.io.obj.DecodedImages`) decodes each image's
    bytes once however many materials, textures or image entries name them, under the pixel caps;
    ``limits`` asks for no image at all."""
    from PIL import Image

    from engine.meshdata import Material, as_rgba

    if material is None:
        return Material(name="default")
    mat = doc.materials[material]
    pbr = mat.pbrMetallicRoughness
    factor = tuple(float(c) for c in (pbr.baseColorFactor if pbr and pbr.baseColorFactor else (1, 1, 1, 1)))
    image = None
    info = pbr.baseColorTexture if pbr is not None else None
    if info is not None and info.index is not None and limits.textures:
        source = doc.textures[info.index].source
        img = doc.images[source] if source is not None else None
        if img is not None and img.bufferView is not None:
            data, _ = _buffer_view(doc, blob, img.bufferView)
            what = f"image {source} of material {mat.name!r}"
            try:
                with Image.open(io.BytesIO(data)) as im:
                    key = hashlib.blake2b(data, digest_size=16).digest()  # the bytes, wherever they sit
                    image = images.decode(key, im.size, what, lambda im=im: as_rgba(im), data=data)
            except MeshError:
                raise
            except Image.DecompressionBombError as exc:  # Pillow's own cap, twice the pixel limit
                raise MeshError(f"{what} is too large: {exc}", code="image_too_large") from exc
            except Exception as exc:
                raise MeshError(f"{what} cannot be read: {type(exc).__name__}", code="parse_error") from exc
        elif img is not None and img.uri:
            raise MeshError(
                "the glTF refers to an external image; upload a .glb or a .zip bundle", code="parse_error"
            )
    return Material(name=mat.name or name, base_color=factor, image=image)  # type: ignore[arg-type]


def load_glb_scene(path: str | Path, name: str | None = None, *, data: bytes | None = None, limits=None):
    """Flatten a binary glTF (the default scene's node tree, every instance) into a world-space Mesh
    with its :class:`SceneMap` (``mesh.scene``); ``data``: the file's bytes when they are not at
    ``path`` (a .gltf packed as a .glb). Raises :class:`MeshError` with a code."""
    from pygltflib import GLTF2

    from engine.meshdata import Mesh, MeshLimits

    path = Path(path)
    data = path.read_bytes() if data is None else data
    limits = limits or MeshLimits()
    json_chunk, blob = glb_parts(data)
    check_gltf_sizes(json_chunk, limits.max_gltf_entries, limits.max_materials)
    try:
        doc = GLTF2.from_json(json_chunk.decode("utf-8"))
    except Exception as exc:
        raise MeshError(f"the glb file cannot be parsed: {exc}", code="parse_error") from exc
    try:
        return _flatten_doc(doc, blob, data, name or path.stem, Mesh, limits)
    except MeshError:
        raise
    except (IndexError, KeyError, TypeError, ValueError, AttributeError) as exc:
        raise MeshError(f"the glb file cannot be parsed: {exc}", code="parse_error") from exc


# one primitive's geometry: positions (V, 3) float64, triangles (F, 3) int64, uv (V, 2) float64 or None
_Geometry = tuple[np.ndarray, np.ndarray, np.ndarray | None]


def _read_primitives(doc, blob: bytes) -> tuple[list[Primitive], list[_Geometry], dict[tuple[int, int], int]]:
    """Every triangle primitive of ``doc``'s meshes, read once: (primitives, geometry, prim_of).

    geometry: one :data:`_Geometry` per primitive (its uv v up, None without its TEXCOORD set);
    prim_of: {(glTF mesh, primitive index): index into both lists}. Primitives that are not triangles,
    or have no POSITION or no triangle, are left out."""
    primitives: list[Primitive] = []
    geometry: list[_Geometry] = []
    prim_of: dict[tuple[int, int], int] = {}
    for mi, mesh in enumerate(doc.meshes):
        for pi, prim in enumerate(mesh.primitives):
            mode = TRIANGLES if prim.mode is None else prim.mode
            if prim.attributes.POSITION is None or mode not in (TRIANGLES, TRIANGLE_STRIP, TRIANGLE_FAN):
                continue
            pos = read_accessor(doc, blob, prim.attributes.POSITION).astype(np.float64)
            if prim.indices is not None:
                idx = read_accessor(doc, blob, prim.indices).reshape(-1).astype(np.int64)
            else:
                idx = np.arange(len(pos), dtype=np.int64)
            tri = triangle_list(idx, mode)
            if len(tri) == 0:
                continue
            if tri.max() >= len(pos) or tri.min() < 0:
                raise MeshError(f"primitive {pi} of mesh {mi} indexes past its vertices", code="parse_error")
            tex = _texcoord_set(doc, prim.material)
            accessor = getattr(prim.attributes, f"TEXCOORD_{tex}", None)
            uv = None
            if accessor is not None:
                uv = read_accessor(doc, blob, accessor).astype(np.float64)[:, :2].copy()
                uv[:, 1] = 1.0 - uv[:, 1]  # glTF's v runs down the image; ours is OpenGL's (v up)
            prim_of[(mi, pi)] = len(primitives)
            sets = 0
            while getattr(prim.attributes, f"TEXCOORD_{sets}", None) is not None:
                sets += 1
            primitives.append(
                Primitive(mi, pi, prim.material, tex if uv is not None else None, len(tri), sets)
            )
            geometry.append((pos, tri, uv))
    return primitives, geometry, prim_of


def _place_instances(
    doc, geometry: list[_Geometry], prim_of: dict[tuple[int, int], int], limits
) -> list[tuple[int, np.ndarray]]:
    """The mesh instances of the default scene's node tree, in walk order: [(node, (4, 4) world
    matrix)]. The placement and face limits are checked as each instance is placed, before any vertex
    is copied; a node graph that is not a forest, too deep or too large is a ``parse_error``."""
    scene_index = doc.scene if doc.scene is not None else 0
    roots = doc.scenes[scene_index].nodes if doc.scenes else range(len(doc.nodes))
    # count what the instances add up to while placing them, before any vertex is copied: 500 nodes
    # sharing one mesh cost 500 copies once flattened, from a file that holds the mesh once
    mesh_faces = [
        sum(geometry[prim_of[(mi, pi)]][1].shape[0] for pi in range(len(m.primitives)) if (mi, pi) in prim_of)
        for mi, m in enumerate(doc.meshes)
    ]
    placed_faces = placements = 0
    instances: list[tuple[int, np.ndarray]] = []  # (node, world matrix)
    roots = list(roots)
    check_node_forest(doc, roots)
    stack = [(int(n), np.eye(4), 0) for n in reversed(roots)]
    visits = 0
    while stack:
        visits += 1
        if visits > len(doc.nodes):  # trees visit each node once; a guard all the same
            raise MeshError("the glTF node walk visits more nodes than the file has", code="parse_error")
        node_index, parent, depth = stack.pop()
        if depth > 64:
            raise MeshError("the glTF node hierarchy is deeper than 64 levels (a cycle?)", code="parse_error")
        node = doc.nodes[node_index]
        world = parent @ local_matrix(node)
        if node.mesh is not None:
            instances.append((node_index, world))
            placed_faces += mesh_faces[node.mesh]
            placements += len(doc.meshes[node.mesh].primitives)
            if placements > limits.max_placements:
                raise MeshError(
                    f"the scene places more than {limits.max_placements} primitives ({len(instances)} nodes "
                    "so far); merge its parts or raise MESHTEX_MAX_PLACEMENTS",
                    code="too_many_parts",
                )
            if placed_faces > limits.max_faces:
                raise MeshError(
                    f"the scene has more than {limits.max_faces} faces once its mesh instances are placed "
                    f"({len(instances)} so far); the limit is MESHTEX_MAX_FACES",
                    code="too_many_faces",
                )
        if len(stack) > 1_000_000:
            raise MeshError("the glTF node graph places over a million nodes", code="parse_error")
        stack.extend((int(c), world, depth + 1) for c in reversed(node.children or []))
    return instances


def _flatten_doc(doc, blob: bytes, data: bytes, name: str, mesh_cls, limits):
    primitives, geometry, prim_of = _read_primitives(doc, blob)
    instances = _place_instances(doc, geometry, prim_of, limits)

    decoded = DecodedImages(limits.max_image_pixels, limits.max_total_image_pixels)
    verts, faces, uvs, face_prim, face_node, face_mat = [], [], [], [], [], []
    material_slot: dict[int | None, int] = {}
    materials = []
    offset = 0
    face_offset = 0
    placed: list[Instance] = []
    any_uv = False
    for node_index, world in instances:
        for pi in range(len(doc.meshes[doc.nodes[node_index].mesh].primitives)):
            k = prim_of.get((doc.nodes[node_index].mesh, pi))
            if k is None:
                continue
            pos, tri, uv = geometry[k]
            v = pos @ world[:3, :3].T + world[:3, 3]
            f = tri
            flipped = bool(np.linalg.det(world[:3, :3]) < 0)
            if flipped:  # a mirroring transform flips the winding
                f = f[:, [0, 2, 1]]
            placed.append(Instance(node_index, k, offset, len(v), face_offset, len(f), flipped))
            mat = primitives[k].material
            if mat not in material_slot:
                material_slot[mat] = len(materials)
                materials.append(_base_color(doc, blob, mat, f"material_{len(materials)}", decoded, limits))
            verts.append(v)
            faces.append(f + offset)
            uvs.append(uv if uv is not None else np.full((len(v), 2), np.nan))
            any_uv = any_uv or uv is not None
            face_prim.append(np.full(len(f), k, dtype=np.int64))
            face_node.append(np.full(len(f), node_index, dtype=np.int64))
            face_mat.append(np.full(len(f), material_slot[mat], dtype=np.int64))
            offset += len(v)
            face_offset += len(f)
    if not faces:
        raise MeshError("the file has no triangle faces (a point cloud or lines?)", code="no_faces")
    names = {i: m.name or f"material_{i}" for i, m in enumerate(doc.materials)}
    scene = SceneMap(
        tuple(primitives), np.concatenate(face_prim), np.concatenate(face_node), data, names, tuple(placed)
    )
    mesh = mesh_cls(
        vertices=np.concatenate(verts),
        faces=np.concatenate(faces).astype(np.int64),
        uv=np.concatenate(uvs) if any_uv else None,
        face_material=np.concatenate(face_mat),
        materials=tuple(materials),
        source_format="glb",
        name=name,
        scene=scene,
    )
    return mesh
