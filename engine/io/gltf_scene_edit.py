"""The GLB of a glTF scene as an edit of the input document: every node, mesh, primitive, material
property, extension, animation and skin is the input's; the materials a job textures are pointed at
their surfaces, and each primitive it unwrapped is re-indexed at the atlas seams with the atlas UVs as
a new TEXCOORD set. The looks' textures, and the pruning of what the edit left unreferenced (the
replaced images, the old attributes), are the GLB writer's (:mod:`engine.io.glb`)."""

from __future__ import annotations

import json

import numpy as np

from engine.io.gltf_doc import appenders, new_accessor
from engine.io.result import ATLAS, TextureResult

Pointed = dict[int, tuple[object, int]]  # glTF material -> (its surface, the TEXCOORD set it reads)


def scene_document(result: TextureResult) -> tuple[dict, bytearray, Pointed]:
    """The input glTF of ``result``'s scene as JSON (edited), its buffer with the new geometry
    appended, and the materials to point at the looks' textures: each material of the first look's
    slots on the TEXCOORD set its base colour used, and each unwrapped primitive's atlas material."""
    from pygltflib import GLTF2

    from engine.io.scene import glb_parts

    scene, plan = result.mesh.scene, result.scene_uv
    json_chunk, blob = glb_parts(scene.source)
    doc = json.loads(json_chunk)  # edited as JSON, so every value and default stays as it was written
    reader = GLTF2.from_json(json_chunk.decode("utf-8"))  # only to read accessors
    out = bytearray(blob)
    append, _ = appenders(doc, out)
    materials = doc.setdefault("materials", [])
    pointed: Pointed = {}
    for material in sorted(result.looks[0].slots()):
        old = materials[material].get("pbrMetallicRoughness", {}).get("baseColorTexture") or {}
        pointed[material] = (material, int(old.get("texCoord", 0)))
    unwrapped = [k for k, p in enumerate(plan.primitives) if p.mode == "unwrap"]
    if unwrapped and ATLAS in result.looks[0].textures:
        _unwrap_into_atlas(doc, scene, plan, unwrapped, reader, blob, append, pointed)
    return doc, out, pointed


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
    doc: dict, scene, plan, unwrapped: list[int], reader, blob: bytes, append, pointed: dict
) -> None:
    """Re-index each ``unwrapped`` primitive of ``doc`` (JSON, edited in place) at its atlas seams:
    its vertex attributes and morph targets gathered by ``plan``'s vertex map, the atlas UVs added as
    its new TEXCOORD set, new triangle indices, and its material pointed at the atlas (see
    :func:`_atlas_material`): ``pointed`` records each atlas material and its TEXCOORD set."""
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
        attrs[f"TEXCOORD_{p.texcoord}"] = new_accessor(accessors, append, uv, 5126, "VEC2", 34962)
        big = len(p.vertex_map) > 65535
        idx = p.faces.astype(np.uint32 if big else np.uint16).reshape(-1, 1)
        prim["indices"] = new_accessor(accessors, append, idx, 5125 if big else 5123, "SCALAR", 34963)
        prim["mode"] = 4
        key = (info.material, p.texcoord)
        if key not in atlas_material:
            mat_index = _atlas_material(materials, info.material, kept_materials, atlas_material)
            pointed[mat_index] = (ATLAS, p.texcoord)
            atlas_material[key] = mat_index
        prim["material"] = atlas_material[key]
