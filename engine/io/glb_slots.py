"""The GLB of an OBJ input that keeps its material slots: the mesh as loaded, one primitive per slot
with faces, each slot's own texture at its own UVs: the job's texture on the slots it textured, the
input's own image on the slots a ``materials`` selection kept (or only their colour), as the zip's OBJ
and the USDZ write them."""

from __future__ import annotations

import numpy as np
import torch

from engine.io.export import add_variants, appenders, object_name, one_mesh_document, pack_glb
from engine.meshdata import Mesh
from engine.params import texture_name

Texture = torch.Tensor | np.ndarray


def slots_glb_bytes(
    geo: Mesh,
    textured: dict[int, Texture],
    *,
    keep: frozenset[int] = frozenset(),
    looks: list[tuple[str, dict[int, Texture]]] | None = None,
) -> bytes:
    """A binary glTF 2.0 of ``geo`` (the mesh as loaded, its own UVs): slot ``s`` shows
    ``textured[s]`` (the job's texture baked in its UVs), a ``keep`` slot its own image and colour;
    a slot in neither its colour only. ``looks`` ([(name, {slot: texture})], the first being
    ``textured``): every look as a ``KHR_materials_variants`` variant of the textured slots' materials."""
    name = object_name(geo)
    doc = one_mesh_document(name)
    out = bytearray()
    append, add_texture = appenders(doc, out)
    first = looks[0][0] if looks else None
    slots = (
        np.asarray(geo.face_material, np.int64)
        if len(geo.materials) > 1
        else np.zeros(geo.num_faces, np.int64)
    )
    uv = np.nan_to_num(geo.uv, nan=0.0) if geo.uv is not None else None
    pointed: dict[int, int] = {}
    for slot in np.unique(slots).tolist():
        material = geo.materials[slot] if geo.materials else None
        slot_name = material.name if material is not None else name
        image = textured.get(slot)
        own = slot not in textured and slot in keep and material is not None and material.image is not None
        mat: dict = {
            "name": slot_name + (f" ({first})" if first and image is not None else ""),
            "pbrMetallicRoughness": {"metallicFactor": 0.0, "roughnessFactor": 1.0},
            "doubleSided": True,
        }
        pbr = mat["pbrMetallicRoughness"]
        if image is not None:
            pbr["baseColorTexture"] = {"index": add_texture(image, texture_name(first, slot_name))}
            pbr["baseColorFactor"] = [1.0, 1.0, 1.0, 1.0]
            pointed[len(doc["materials"])] = slot
        else:
            pbr["baseColorFactor"] = [float(c) for c in (material.base_color if material else (1, 1, 1, 1))]
            if own:
                pbr["baseColorTexture"] = {
                    "index": add_texture(material.image, texture_name(None, slot_name))
                }
        doc["materials"].append(mat)
        attributes = slot_primitive(
            doc, append, geo, uv if (image is not None or own) else None, slots == slot
        )
        doc["meshes"][0]["primitives"].append(
            {
                "attributes": attributes,
                "indices": len(doc["accessors"]) - 1,
                "material": len(doc["materials"]) - 1,
                "mode": 4,
            }
        )
    if looks and len(looks) > 1:
        add_variants(doc, append, add_texture, pointed, looks)
    return pack_glb(doc, out)


def slot_primitive(doc: dict, append, geo: Mesh, uv: np.ndarray | None, faces: np.ndarray) -> dict:
    """One slot's vertices (only those its ``faces`` (F,) bool use), their UVs when given and its
    indices, appended as accessors (the indices last); the primitive's attributes."""
    used = geo.faces[faces]
    verts, local = np.unique(used.reshape(-1), return_inverse=True)
    positions = np.ascontiguousarray(geo.vertices[verts], dtype=np.float32)
    doc["accessors"].append(
        {
            "bufferView": append(positions.tobytes(), target=34962),
            "componentType": 5126,
            "count": len(positions),
            "type": "VEC3",
            "min": positions.min(0).tolist(),
            "max": positions.max(0).tolist(),
        }
    )
    attributes = {"POSITION": len(doc["accessors"]) - 1}
    if uv is not None:
        tex = np.ascontiguousarray(np.stack([uv[verts, 0], 1.0 - uv[verts, 1]], 1), dtype=np.float32)
        view = append(tex.tobytes(), target=34962)
        doc["accessors"].append(
            {"bufferView": view, "componentType": 5126, "count": len(tex), "type": "VEC2"}
        )
        attributes["TEXCOORD_0"] = len(doc["accessors"]) - 1
    indices = np.ascontiguousarray(local, dtype=np.uint32)
    view = append(indices.tobytes(), target=34963)
    doc["accessors"].append(
        {"bufferView": view, "componentType": 5125, "count": len(indices), "type": "SCALAR"}
    )
    return attributes
