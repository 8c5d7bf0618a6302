"""A glTF document being written: its buffer and appenders, a material's texture slots, the pruning of
what nothing references, and the binary container."""

from __future__ import annotations

import json
import struct
from collections.abc import Iterator

from engine.io.png import texture_png

VARIANTS_EXT = "KHR_materials_variants"


def one_mesh_document(name: str) -> dict:
    """A glTF document of one node and one mesh named ``name``, with no primitive yet."""
    return {
        "asset": {"version": "2.0", "generator": "meshtex"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0, "name": name}],
        "meshes": [{"name": name, "primitives": []}],
        "materials": [],
        "accessors": [],
    }


def appenders(doc: dict, out: bytearray):
    """(append(data, stride, target) -> bufferView, add_texture(texture, name) -> texture index) that
    write into ``doc`` and its buffer ``out``; a texture added twice under one name is stored once."""

    def listed(key: str) -> list:
        return doc.setdefault(key, [])

    if not doc.get("buffers"):
        doc["buffers"] = [{"byteLength": 0}]

    def append(data: bytes, *, stride: int | None = None, target: int | None = None) -> int:
        out.extend(b"\x00" * (-len(out) % 4))
        view = {"buffer": 0, "byteOffset": len(out), "byteLength": len(data)}
        if stride is not None:
            view["byteStride"] = stride
        if target is not None:
            view["target"] = target
        listed("bufferViews").append(view)
        out.extend(data)
        return len(doc["bufferViews"]) - 1

    sampler: list[int] = []
    added: dict[str, int] = {}

    def add_texture(texture, name: str) -> int:
        if name in added:
            return added[name]
        if not sampler:
            samplers = listed("samplers")
            samplers.append({"magFilter": 9729, "minFilter": 9987, "wrapS": 10497, "wrapT": 10497})
            sampler.append(len(samplers) - 1)
        view = append(texture_png(texture))
        listed("images").append({"bufferView": view, "mimeType": "image/png", "name": name})
        listed("textures").append({"sampler": sampler[0], "source": len(doc["images"]) - 1})
        added[name] = len(doc["textures"]) - 1
        return added[name]

    return append, add_texture


def new_accessor(accessors: list, append, array, component: int, kind: str, target: int) -> int:
    """A new accessor of ``array`` (N rows, as its bytes are) appended to ``accessors``; its index."""
    view = append(array.tobytes(), target=target)
    accessors.append({"bufferView": view, "componentType": component, "count": len(array), "type": kind})
    return len(accessors) - 1


def set_path(obj: dict, path: tuple[str, ...], value) -> None:
    """``obj[path[0]]...[path[-1]] = value``, making the dicts on the way."""
    for key in path[:-1]:
        obj = obj.setdefault(key, {})
    obj[path[-1]] = value


def get_path(obj: dict, path: tuple[str, ...]):
    for key in path:
        obj = (obj or {}).get(key)
    return obj


def pack_glb(doc: dict, out: bytearray) -> bytes:
    """A binary glTF of the JSON ``doc`` and the one buffer ``out`` (padded, its length set)."""
    out.extend(b"\x00" * (-len(out) % 4))
    doc["buffers"][0]["byteLength"] = len(out)
    body = json.dumps(doc, separators=(",", ":")).encode("utf-8")
    body += b" " * (-len(body) % 4)
    total = 12 + 8 + len(body) + 8 + len(out)
    return b"".join(
        [
            struct.pack("<4sII", b"glTF", 2, total),
            struct.pack("<II", len(body), 0x4E4F534A),
            body,
            struct.pack("<II", len(out), 0x004E4942),
            bytes(out),
        ]
    )


# extensions whose references the pruning knows (a document using another is written unpruned)
KNOWN_EXTENSIONS = {
    VARIANTS_EXT,
    "KHR_texture_transform",
    "KHR_lights_punctual",
    "KHR_mesh_quantization",
    "KHR_materials_emissive_strength",
    "KHR_materials_ior",
    "KHR_materials_specular",
    "KHR_materials_transmission",
    "KHR_materials_volume",
    "KHR_materials_clearcoat",
    "KHR_materials_sheen",
    "KHR_materials_unlit",
    "KHR_materials_iridescence",
    "KHR_materials_anisotropy",
    "KHR_materials_dispersion",
    "KHR_materials_pbrSpecularGlossiness",
    "KHR_texture_basisu",
    "EXT_texture_webp",
    "EXT_texture_avif",
    "EXT_mesh_gpu_instancing",
}
PRUNED = ("materials", "textures", "images", "samplers", "accessors", "bufferViews")  # in this order


def prune(doc: dict, out: bytearray) -> bytearray:
    """Drop the materials, textures, images, samplers, accessors and buffer views nothing references
    (an edited input's replaced textures and attributes), renumbering the references, and the bytes of
    the dropped views from the one buffer. Returns the new buffer (``out`` when nothing could go)."""
    if set(doc.get("extensionsUsed") or ()) - KNOWN_EXTENSIONS:
        return out
    for kind in PRUNED:
        refs = [(c, k) for c, k in _references(doc, kind) if isinstance(c.get(k), int)]
        used = sorted({c[k] for c, k in refs})
        items = doc.get(kind) or []
        if len(used) == len(items):
            continue
        renumber = {old: new for new, old in enumerate(used)}
        for c, k in refs:
            c[k] = renumber[c[k]]
        if used:
            doc[kind] = [items[i] for i in used]
        else:
            doc.pop(kind, None)
    return _compact(doc, out)


def _compact(doc: dict, out: bytearray) -> bytearray:
    """The one buffer holding only the bytes of ``doc``'s buffer views, each 4-byte aligned."""
    views = doc.get("bufferViews") or []
    if len(doc.get("buffers") or []) != 1 or any(v.get("buffer", 0) != 0 for v in views):
        return out
    new = bytearray()
    for view in views:
        start, length = view.get("byteOffset", 0), view["byteLength"]
        new.extend(b"\x00" * (-len(new) % 4))
        chunk = out[start : start + length]
        view["byteOffset"] = len(new)
        new.extend(chunk)
    return new


def _references(doc: dict, kind: str) -> Iterator[tuple[dict, str]]:
    """(container, key) of every reference to an entry of ``doc[kind]``."""
    prims = [p for m in doc.get("meshes") or [] for p in m.get("primitives") or []]
    if kind == "materials":
        for p in prims:
            yield p, "material"
            for mapping in ((p.get("extensions") or {}).get(VARIANTS_EXT) or {}).get("mappings") or []:
                yield mapping, "material"
    elif kind == "textures":
        for material in doc.get("materials") or []:
            yield from _texture_infos(material)
    elif kind in ("images", "samplers"):
        for texture in doc.get("textures") or []:
            if kind == "samplers":
                yield texture, "sampler"
                continue
            yield texture, "source"
            for ext in (texture.get("extensions") or {}).values():
                yield ext, "source"
    elif kind == "accessors":
        yield from _accessor_refs(doc, prims)
    elif kind == "bufferViews":
        for accessor in doc.get("accessors") or []:
            yield accessor, "bufferView"
            sparse = accessor.get("sparse") or {}
            for part in ("indices", "values"):
                if part in sparse:
                    yield sparse[part], "bufferView"
        for image in doc.get("images") or []:
            yield image, "bufferView"


def _texture_infos(value) -> Iterator[tuple[dict, str]]:
    """Every texture info under a material (``baseColorTexture``, ``normalTexture``, an
    extension's ``...Texture``): (the info, "index")."""
    if isinstance(value, dict):
        for key, item in value.items():
            if key == "extras":  # an application's own data, not glTF's
                continue
            if key.endswith("Texture") and isinstance(item, dict) and "index" in item:
                yield item, "index"
            yield from _texture_infos(item)
    elif isinstance(value, list):
        for item in value:
            yield from _texture_infos(item)


def _accessor_refs(doc: dict, prims: list[dict]) -> Iterator[tuple[dict, str]]:
    for p in prims:
        attrs = p.get("attributes") or {}
        yield from ((attrs, name) for name in attrs)
        yield p, "indices"
        for target in p.get("targets") or []:
            yield from ((target, name) for name in target)
    for skin in doc.get("skins") or []:
        yield skin, "inverseBindMatrices"
    for animation in doc.get("animations") or []:
        for sampler in animation.get("samplers") or []:
            yield sampler, "input"
            yield sampler, "output"
    for node in doc.get("nodes") or []:
        attrs = ((node.get("extensions") or {}).get("EXT_mesh_gpu_instancing") or {}).get("attributes") or {}
        yield from ((attrs, name) for name in attrs)
