"""Stage 9, export: GLB (glTF 2.0, PBR baseColorTexture as an sRGB PNG), an OBJ+MTL+PNG zip, PNGs.

Outputs keep the input's coordinates and face order; vertices are those of the UV layout (split at
seams, as glTF needs one UV per vertex).
"""

from __future__ import annotations

import io
import os
import weakref
import zipfile
from pathlib import Path

import numpy as np
import torch

from engine.geometry.render import tensor_to_image
from engine.io.obj_flat import flat_mtl, flat_obj
from engine.meshdata import Mesh
from engine.params import texture_name


def texture_image(texture: torch.Tensor | np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 from a (3, T, T) float tensor in [0, 1] (or pass an image through)."""
    if isinstance(texture, torch.Tensor):
        return tensor_to_image(texture)
    return np.asarray(texture, np.uint8)[..., :3]


PNG_LEVEL = 3  # zlib level: 2.5x faster than PIL's 6 on a 4096² texture, 15 % larger (benchmarks §22)


def png_bytes(image: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.asarray(image, np.uint8)).save(buf, format="PNG", compress_level=PNG_LEVEL)
    return buf.getvalue()


ENCODED: dict[int, tuple[int, bytes]] = {}  # id of a texture tensor -> (its version, its PNG)


def texture_png(texture: torch.Tensor | np.ndarray) -> bytes:
    """The PNG of a (3, T, T) texture, encoded once however many outputs (GLB, zip, PNG, USDZ) hold
    the same tensor; the entry goes with the tensor."""
    if not isinstance(texture, torch.Tensor):
        return png_bytes(texture_image(texture))
    key, version = id(texture), texture._version
    hit = ENCODED.get(key)
    if hit is not None and hit[0] == version:
        return hit[1]
    data = png_bytes(texture_image(texture))
    if hit is None:
        weakref.finalize(texture, ENCODED.pop, key, None)
    ENCODED[key] = (version, data)
    return data


def atomic_write(path: str | os.PathLike[str], data: bytes) -> None:
    """Write then rename, so a reader never sees half a file."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def object_name(mesh: Mesh) -> str:
    """The input's object name: an OBJ's first ``o`` name, else the mesh's own (its file's stem)."""
    objects = [o for o in getattr(mesh.obj, "objects", ()) if o]
    return objects[0] if objects else (mesh.name or "mesh")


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


def glb_bytes(mesh: Mesh, texture: torch.Tensor | np.ndarray, *, look: str | None = None) -> bytes:
    """A binary glTF 2.0 of the mesh with ``texture`` as its PBR base colour (metal 0, rough 1,
    double-sided): one node and mesh named after the input's object (:func:`object_name`), one
    primitive per material slot with faces, each material named after its slot (the OBJ's ``usemtl``,
    the file's material names) and all sharing the one image. ``look``: a job's first look, whose name
    follows each material's in parentheses."""
    if mesh.uv is None or not np.isfinite(mesh.uv).all():
        raise ValueError("mesh must have complete UVs to export a textured GLB")
    name = object_name(mesh)
    doc = one_mesh_document(name)
    out = bytearray()
    append, add_texture = appenders(doc, out)
    image = add_texture(texture, texture_name(look))
    positions = np.ascontiguousarray(mesh.vertices, dtype=np.float32)
    view = append(positions.tobytes(), target=34962)
    doc["accessors"].append(
        {
            "bufferView": view,
            "componentType": 5126,
            "count": len(positions),
            "type": "VEC3",
            "min": positions.min(0).tolist(),
            "max": positions.max(0).tolist(),
        }
    )
    uv = np.ascontiguousarray(np.stack([mesh.uv[:, 0], 1.0 - mesh.uv[:, 1]], 1), dtype=np.float32)
    view = append(uv.tobytes(), target=34962)
    doc["accessors"].append({"bufferView": view, "componentType": 5126, "count": len(uv), "type": "VEC2"})
    slots = np.asarray(mesh.face_material) if len(mesh.materials) > 1 else np.zeros(mesh.num_faces, np.int64)
    for slot in np.unique(slots):
        faces = np.ascontiguousarray(mesh.faces[slots == slot], dtype=np.uint32).reshape(-1)
        view = append(faces.tobytes(), target=34963)
        doc["accessors"].append(
            {"bufferView": view, "componentType": 5125, "count": len(faces), "type": "SCALAR"}
        )
        slot_name = mesh.materials[int(slot)].name if mesh.materials else name
        doc["materials"].append(
            {
                "name": slot_name + (f" ({look})" if look else ""),
                "pbrMetallicRoughness": {
                    "baseColorTexture": {"index": image},
                    "baseColorFactor": [1.0, 1.0, 1.0, 1.0],
                    "metallicFactor": 0.0,
                    "roughnessFactor": 1.0,
                },
                "doubleSided": True,
            }
        )
        doc["meshes"][0]["primitives"].append(
            {
                "attributes": {"POSITION": 0, "TEXCOORD_0": 1},
                "indices": len(doc["accessors"]) - 1,
                "material": len(doc["materials"]) - 1,
                "mode": 4,
            }
        )
    return pack_glb(doc, out)


def obj_zip_bytes(
    mesh: Mesh,
    texture: torch.Tensor | np.ndarray,
    *,
    stem: str = "model",
    layout=None,
    textures: dict | None = None,
    geometry: Mesh | None = None,
    variants: list | None = None,
    keep: frozenset[int] | None = None,
) -> bytes:
    """A zip of ``stem``.obj, ``stem``.mtl and texture.png (1-based OBJ indices, v up UVs).

    With an OBJ input's ``layout`` (:class:`engine.io.obj.ObjLayout`) the OBJ keeps its objects, groups
    and material slots, and the MTL each slot's other maps (copied into the zip) and values. With
    ``textures`` ({slot: (3, T, T)}), each slot's ``map_Kd`` names its own texture, baked in the UVs of
    ``geometry`` (the mesh as loaded); otherwise every slot's names texture.png on ``mesh``'s UVs.

    ``variants`` ([(name, texture, textures)], the first being ``texture`` and ``textures``): one
    more MTL per look, ``stem``_<name>.mtl, naming that look's own PNGs (the OBJ's ``mtllib`` names
    the first look's; a viewer switches looks by loading another MTL). ``keep``: slots that keep their
    own MTL block and maps (a ``materials`` selection's others).
    """
    if not textures and (mesh.uv is None or not np.isfinite(mesh.uv).all()):
        raise ValueError("mesh must have complete UVs to export a textured OBJ")
    geo = geometry if textures and geometry is not None else mesh

    def look_files(texture, textures, look: str | None) -> tuple[str, dict]:
        """One look's MTL text and {file name: image}, named by :func:`texture_name`."""
        if layout is None:
            mtl, named = flat_mtl(mesh, look, keep=keep or frozenset())
            return mtl, {n: texture if image is None else image for n, image in named.items()}
        from engine.io.obj import mtl_text

        if textures:
            first = {}  # slots that share a texture share its file
            for slot in sorted(textures):
                first.setdefault(id(textures[slot]), slot)
            names = {
                slot: texture_name(look, geo.materials[first[id(textures[slot])]].name)
                for slot in sorted(textures)
            }
            images = {names[slot]: textures[slot] for slot in names}
        else:
            slots = [i for i in range(len(mesh.materials)) if i not in (keep or ())]
            names = dict.fromkeys(slots, texture_name(look))
            images = {texture_name(look): texture}
        return mtl_text(geo, layout, names), images

    if layout is None:
        obj = flat_obj(mesh, stem, object_name(mesh), keep=keep or frozenset(), source=geometry)
    else:
        from engine.io.obj import obj_text

        obj = obj_text(geo, layout, mtllib=f"{stem}.mtl")
    first_look = variants[0][0] if variants else None
    mtl, images = look_files(texture, textures, first_look)
    mtls = {f"{stem}.mtl": mtl}
    for name, look_texture, look_textures in (variants or [])[1:]:
        text, more = look_files(look_texture, look_textures, name)
        mtls[f"{stem}_{name}.mtl"] = text
        images.update(more)
    if variants:  # the first look's MTL under its own name too, beside the others
        mtls[f"{stem}_{first_look}.mtl"] = mtl
    files = {} if layout is None else {n: d for n, d in layout.files.items() if n not in images}
    if layout is not None:  # a kept slot's own map_Kd goes with it
        from engine.io.obj import map_file

        for slot in range(len(mesh.materials)):
            if slot in (textures or {}) or (not textures and slot not in (keep or ())):
                continue
            for line in layout.mtl.get(mesh.materials[slot].name, []):
                ref = map_file(line)
                if ref in layout.kd_files and ref not in images:
                    files[ref] = layout.kd_files[ref]
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        zf.writestr(f"{stem}.obj", obj)
        for name, text in mtls.items():
            zf.writestr(name, text)
        for name, image in images.items():  # a PNG is compressed already
            zf.writestr(name, texture_png(image), compress_type=zipfile.ZIP_STORED)
        for name, data in files.items():
            zf.writestr(name, data)
    return buf.getvalue()


def obj_structure(
    mesh: Mesh,
    *,
    material_textures: dict | None = None,
    source: Mesh | None = None,
    chosen: frozenset[int] | None = None,
) -> dict:
    """:func:`obj_zip_bytes`' keyword arguments that keep an OBJ input's structure (none otherwise):
    ``mesh`` as textured, its ``material_textures`` per slot over the ``source`` mesh as loaded, and the
    slots a ``materials`` selection ``chosen`` (the others keep their own files)."""
    if mesh.obj is None:  # flattened: a selection's other slots keep their own images and UVs
        if chosen is None or source is None:
            return {}
        return {"keep": frozenset(range(len(mesh.materials))) - chosen, "geometry": source}
    if mesh.scene is None and material_textures and source is not None:
        return {"layout": mesh.obj, "textures": material_textures, "geometry": source}
    if chosen is not None:
        return {"layout": mesh.obj, "keep": frozenset(range(len(mesh.materials))) - chosen}
    return {"layout": mesh.obj}


def scene_glb_bytes(
    scene,
    textures: dict[int, torch.Tensor | np.ndarray],
    *,
    plan=None,
    atlas: torch.Tensor | np.ndarray | None = None,
    variants: list | None = None,
) -> bytes:
    """The input binary glTF of ``scene`` (:class:`engine.io.scene.SceneMap`) as an edit.

    Each material in ``textures`` gets its generated image as ``baseColorTexture`` (on the TEXCOORD set
    its base colour used) and a white ``baseColorFactor``. Each primitive that ``plan``
    (:class:`engine.geometry.scene_uv.SceneUV`) unwrapped gets the ``atlas``: its vertex attributes (and morph
    targets) are re-indexed at the atlas seams, the atlas UVs added as a new TEXCOORD set (the old ones
    kept), and its material pointed at the atlas (a copy of the material when other primitives still
    use it with their own UVs). Every other node, mesh, primitive, material property, extension,
    animation and skin is the input's; the input's binary buffer is kept byte for byte, new data is
    appended after it. ``variants`` ([(name, {material: texture, "atlas": atlas})], the first being
    ``textures`` and ``atlas``) adds every look as a ``KHR_materials_variants`` variant."""
    import json

    from pygltflib import GLTF2

    from engine.io.scene import glb_parts

    json_chunk, blob = glb_parts(scene.source)
    doc = json.loads(json_chunk)  # edited as JSON, so every value and default stays as it was written
    reader = GLTF2.from_json(json_chunk.decode("utf-8"))  # only to read accessors
    out = bytearray(blob)
    append, add_texture = appenders(doc, out)
    pointed: dict[int, object] = {}  # material -> the key of its generated texture in a look

    materials = doc.setdefault("materials", [])
    added: dict[int, int] = {}  # one image for a texture that several materials share
    for material, texture in sorted(textures.items()):
        mat = materials[material]
        old = mat.get("pbrMetallicRoughness", {}).get("baseColorTexture") or {}
        if id(texture) not in added:
            added[id(texture)] = add_texture(texture, f"meshtex {mat.get('name') or material}")
        _point_base_color(mat, added[id(texture)], int(old.get("texCoord", 0)))
        pointed[material] = material

    unwrapped = [k for k, p in enumerate(plan.primitives) if p.mode == "unwrap"] if plan else []
    if unwrapped and atlas is not None:
        atlas_index = add_texture(atlas, "meshtex atlas")
        _unwrap_into_atlas(doc, scene, plan, unwrapped, atlas_index, reader, blob, append, pointed)

    if variants:
        add_variants(doc, append, add_texture, pointed, variants)
    return pack_glb(doc, out)


def _point_base_color(mat: dict, texture: int, texcoord: int) -> None:
    """Point the glTF material ``mat`` (its JSON, edited in place) at ``texture`` on TEXCOORD set
    ``texcoord``, with a white ``baseColorFactor``."""
    pbr = mat.setdefault("pbrMetallicRoughness", {})
    # the bake used the raw TEXCOORD set, so a KHR_texture_transform of the old texture does not apply
    pbr["baseColorTexture"] = {"index": texture, **({"texCoord": texcoord} if texcoord else {})}
    pbr["baseColorFactor"] = [1.0, 1.0, 1.0, 1.0]


def _gathered_accessor(
    accessors: list, append, reader, blob: bytes, accessor: int, vmap: np.ndarray, target: int | None
) -> int:
    """A new accessor (appended to ``accessors``; its index returned) holding the rows ``vmap`` (V',)
    of accessor ``accessor`` (read through ``reader`` from ``blob``), in its component type, written
    little-endian with ``append`` (4-byte aligned elements for vertex attributes)."""
    from engine.io.scene import read_accessor

    acc = accessors[accessor]
    data = read_accessor(reader, blob, accessor, raw=True)[vmap]
    rows = data.astype(data.dtype.newbyteorder("<")).tobytes()
    item = data.dtype.itemsize * data.shape[1]
    stride = None
    if target == 34962 and item % 4:  # vertex attributes are 4-byte aligned per element
        stride = item + (-item % 4)
        padded = np.zeros((len(data), stride), np.uint8)
        padded[:, :item] = np.frombuffer(rows, np.uint8).reshape(len(data), item)
        rows = padded.tobytes()
    new = {
        "bufferView": append(rows, stride=stride, target=target),
        "componentType": acc["componentType"],
        "count": len(data),
        "type": acc["type"],
    }
    if acc.get("normalized"):
        new["normalized"] = True
    if "min" in acc and len(data):
        new["min"], new["max"] = data.min(0).tolist(), data.max(0).tolist()
    accessors.append(new)
    return len(accessors) - 1


def _new_accessor(accessors: list, append, array: np.ndarray, component: int, kind: str, target: int) -> int:
    """A new accessor of ``array`` (N rows, as its bytes are) appended to ``accessors``; its index."""
    view = append(array.tobytes(), target=target)
    accessors.append({"bufferView": view, "componentType": component, "count": len(array), "type": kind})
    return len(accessors) - 1


def _atlas_material(
    materials: list,
    material: int | None,
    kept_materials: set,
    atlas_material: dict[tuple[int | None, int], int],
) -> int:
    """The material an unwrapped primitive of glTF material ``material`` gets for the atlas: a new one
    (no material), a renamed copy (the material is kept elsewhere, or already drawn from the atlas on
    another TEXCOORD set), else the material itself. Copies are appended to ``materials``."""
    import copy

    if material is None:
        materials.append({"name": "meshtex atlas", "doubleSided": True})
        return len(materials) - 1
    if material in kept_materials or any(m == material for m, _ in atlas_material):
        materials.append(copy.deepcopy(materials[material]))
        mat_index = len(materials) - 1
        base = materials[material].get("name") or f"material_{material}"
        materials[mat_index]["name"] = f"{base} (meshtex atlas)"
        return mat_index
    return material


def _unwrap_into_atlas(
    doc: dict, scene, plan, unwrapped: list[int], atlas_index: int, reader, blob: bytes, append, pointed: dict
) -> None:
    """Re-index each ``unwrapped`` primitive of ``doc`` (JSON, edited in place) at its atlas seams:
    its vertex attributes and morph targets gathered by ``plan``'s vertex map, the atlas UVs added as
    its new TEXCOORD set, new triangle indices, and its material pointed at texture ``atlas_index``
    (see :func:`_atlas_material`); ``pointed`` records each atlas material."""
    from functools import partial

    materials = doc["materials"]
    accessors = doc.setdefault("accessors", [])
    gather = partial(_gathered_accessor, accessors, append, reader, blob)
    kept_materials = {
        scene.primitives[k].material for k, p in enumerate(plan.primitives) if p.mode != "unwrap"
    }
    atlas_material: dict[tuple[int | None, int], int] = {}
    for k in unwrapped:
        info, p = scene.primitives[k], plan.primitives[k]
        prim = doc["meshes"][info.mesh]["primitives"][info.index]
        attrs = prim["attributes"]
        for name, accessor in list(attrs.items()):
            attrs[name] = gather(accessor, p.vertex_map, 34962)
        for target in prim.get("targets") or []:
            for name, accessor in list(target.items()):
                target[name] = gather(accessor, p.vertex_map, 34962)
        uv = p.uv.astype(np.float32).copy()
        uv[:, 1] = 1.0 - uv[:, 1]  # glTF's v runs down the image
        attrs[f"TEXCOORD_{p.texcoord}"] = _new_accessor(accessors, append, uv, 5126, "VEC2", 34962)
        big = len(p.vertex_map) > 65535
        idx = p.faces.astype(np.uint32 if big else np.uint16).reshape(-1, 1)
        prim["indices"] = _new_accessor(accessors, append, idx, 5125 if big else 5123, "SCALAR", 34963)
        prim["mode"] = 4
        key = (info.material, p.texcoord)
        if key not in atlas_material:
            mat_index = _atlas_material(materials, info.material, kept_materials, atlas_material)
            _point_base_color(materials[mat_index], atlas_index, p.texcoord)
            pointed[mat_index] = "atlas"
            atlas_material[key] = mat_index
        prim["material"] = atlas_material[key]


def pack_glb(doc: dict, out: bytearray) -> bytes:
    """A binary glTF of the JSON ``doc`` and the one buffer ``out`` (padded, its length set)."""
    import json
    import struct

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


VARIANTS_EXT = "KHR_materials_variants"


def add_variants(doc: dict, append, add_texture, pointed: dict[int, object], variants: list) -> None:
    """``KHR_materials_variants`` in a glTF document being written: one named variant per look of
    ``variants`` ([(name, {key: (3, T, T) texture})], the first being the document's own materials).
    ``pointed`` maps each material that got a generated base colour to its texture's key. Every other
    look gets a copy of each such material with its own image; every primitive using one is mapped,
    variant by variant. Geometry, and the materials no look textures, are stored once."""
    import copy

    materials = doc["materials"]
    # an input's own variants would map primitives to looks this job does not have: they go
    for mesh in doc.get("meshes") or []:
        for prim in mesh.get("primitives") or []:
            (prim.get("extensions") or {}).pop(VARIANTS_EXT, None)
            if prim.get("extensions") == {}:
                del prim["extensions"]
    per_look: dict[int, list[int]] = {m: [m] for m in pointed}
    for name, textures in variants[1:]:
        made: dict[int, int] = {}  # one image per texture of the look
        for m, key in sorted(pointed.items(), key=lambda kv: kv[0]):
            texture = textures[key]
            base = materials[m].get("name") or f"material_{m}"
            base = base.removesuffix(f" ({variants[0][0]})")  # the first look's own suffix, if it has one
            if id(texture) not in made:
                made[id(texture)] = add_texture(
                    texture, texture_name(name, None if key == "texture" else base)
                )
            mat = copy.deepcopy(materials[m])
            mat["name"] = f"{base} ({name})"
            mat["pbrMetallicRoughness"]["baseColorTexture"]["index"] = made[id(texture)]
            materials.append(mat)
            per_look[m].append(len(materials) - 1)
    for mesh in doc.get("meshes") or []:
        for prim in mesh.get("primitives") or []:
            m = prim.get("material")
            if m in per_look:
                mappings = [{"material": mat, "variants": [v]} for v, mat in enumerate(per_look[m])]
                prim.setdefault("extensions", {})[VARIANTS_EXT] = {"mappings": mappings}
    doc.setdefault("extensions", {})[VARIANTS_EXT] = {"variants": [{"name": n} for n, _ in variants]}
    used = doc.setdefault("extensionsUsed", [])
    if VARIANTS_EXT not in used:
        used.append(VARIANTS_EXT)


def variants_glb_bytes(mesh: Mesh, looks: list) -> bytes:
    """:func:`glb_bytes` of the first look with every look of ``looks`` ([(name, (3, T, T) texture)])
    as a ``KHR_materials_variants`` variant."""
    import json

    from engine.io.scene import glb_parts

    json_chunk, blob = glb_parts(glb_bytes(mesh, looks[0][1], look=looks[0][0]))
    doc = json.loads(json_chunk)
    out = bytearray(blob)
    append, add_texture = appenders(doc, out)
    pointed = {m: "texture" for m, mat in enumerate(doc.get("materials") or []) if _base_texture(mat)}
    pack = [(look, {"texture": texture}) for look, texture in looks]
    add_variants(doc, append, add_texture, pointed, pack)
    return pack_glb(doc, out)


def _base_texture(mat: dict) -> dict | None:
    return (mat.get("pbrMetallicRoughness") or {}).get("baseColorTexture")


def appenders(doc: dict, out: bytearray):
    """(append(data, stride, target) -> bufferView, add_texture(texture, name) -> texture index) that
    write into ``doc`` and its buffer ``out``."""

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

    samplers = listed("samplers")
    samplers.append({"magFilter": 9729, "minFilter": 9987, "wrapS": 10497, "wrapT": 10497})
    sampler = len(samplers) - 1

    def add_texture(texture, name: str) -> int:
        view = append(texture_png(texture))
        listed("images").append({"bufferView": view, "mimeType": "image/png", "name": name})
        listed("textures").append({"sampler": sampler, "source": len(doc["images"]) - 1})
        return len(doc["textures"]) - 1

    return append, add_texture
