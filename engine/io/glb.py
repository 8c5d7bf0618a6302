"""model.glb, the one GLB writer: the result's geometry as its kind holds it (one mesh on the job's UVs,
an OBJ's slots in their own UVs, or an edit of the input scene), then every look's channels on the
materials that show them (more than one look: ``KHR_materials_variants``), then nothing left that no
one references. glTF 2.0 binary, PBR metallic-roughness, textures as PNG.

Outputs keep the input's coordinates and face order; a flat mesh's vertices are those of the UV layout
(split at seams, as glTF needs one UV per vertex).
"""

from __future__ import annotations

import copy

import numpy as np

from engine.io.channels import BASE_COLOR, channel
from engine.io.gltf_doc import (
    VARIANTS_EXT,
    appenders,
    one_mesh_document,
    pack_glb,
    prune,
    set_path,
)
from engine.io.gltf_scene_edit import Pointed, scene_document
from engine.io.result import JOB_UV, KEPT, TextureResult, object_name, slot_of_faces, texture_files
from engine.meshdata import Mesh


def glb_bytes(result: TextureResult) -> bytes:
    """The binary glTF of ``result`` (see the module's docstring)."""
    build = {"flat": flat_document, "slots": slots_document, "scene": scene_document}[result.kind]
    doc, out, pointed = build(result)
    paint_looks(doc, out, result, pointed)
    return pack_glb(doc, prune(doc, out))


def first_look_suffix(result: TextureResult) -> str:
    """What the first look's materials' names end with: `` (NAME)`` for a job with variants."""
    return f" ({result.looks[0].name})" if result.named_looks else ""


def flat_document(result: TextureResult) -> tuple[dict, bytearray, Pointed]:
    """One node and mesh named after the input's object, one primitive per material slot with faces,
    each material named after its slot and showing the job's texture (metal 0, rough 1, double-sided)."""
    mesh = result.mesh
    if mesh.uv is None or not np.isfinite(mesh.uv).all():
        raise ValueError("mesh must have complete UVs to export a textured GLB")
    name = object_name(mesh)
    doc, out = one_mesh_document(name), bytearray()
    append, _ = appenders(doc, out)
    add_vertices(doc, append, mesh.vertices, mesh.uv)
    slots = slot_of_faces(mesh)
    pointed: Pointed = {}
    for slot in np.unique(slots):
        faces = np.ascontiguousarray(mesh.faces[slots == slot], dtype=np.uint32).reshape(-1)
        view = append(faces.tobytes(), target=34963)
        doc["accessors"].append(
            {"bufferView": view, "componentType": 5125, "count": len(faces), "type": "SCALAR"}
        )
        slot_name = mesh.materials[int(slot)].name if mesh.materials else name
        pointed[len(doc["materials"])] = (JOB_UV, 0)
        doc["materials"].append(
            {
                "name": slot_name + first_look_suffix(result),
                "pbrMetallicRoughness": {"metallicFactor": 0.0, "roughnessFactor": 1.0},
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
    return doc, out, pointed


def slots_document(result: TextureResult) -> tuple[dict, bytearray, Pointed]:
    """An OBJ input that keeps its material slots: the mesh as loaded, one primitive per slot with
    faces at its own UVs; a textured slot shows its textures, a slot a ``materials`` selection kept
    its own image and colour, any other its colour only (as the zip's OBJ and the USDZ write them)."""
    geo = result.source
    name = object_name(geo)
    doc, out = one_mesh_document(name), bytearray()
    append, add_texture = appenders(doc, out)
    textured, keep, files = result.looks[0].slots(), result.kept(), texture_files(result)
    slots = slot_of_faces(geo)
    uv = np.nan_to_num(geo.uv, nan=0.0) if geo.uv is not None else None
    pointed: Pointed = {}
    for slot in np.unique(slots).tolist():
        material = geo.materials[slot] if geo.materials else None
        slot_name = material.name if material is not None else name
        own = slot not in textured and slot in keep and material is not None and material.image is not None
        mat: dict = {
            "name": slot_name + (first_look_suffix(result) if slot in textured else ""),
            "pbrMetallicRoughness": {"metallicFactor": 0.0, "roughnessFactor": 1.0},
            "doubleSided": True,
        }
        pbr = mat["pbrMetallicRoughness"]
        if slot in textured:
            pointed[len(doc["materials"])] = (slot, 0)
        else:
            pbr["baseColorFactor"] = [float(c) for c in (material.base_color if material else (1, 1, 1, 1))]
            if own:
                own_file = files[(KEPT, slot, BASE_COLOR)]
                pbr["baseColorTexture"] = {"index": add_texture(material.image, own_file)}
        doc["materials"].append(mat)
        shown = uv if (slot in textured or own) else None
        attributes = slot_primitive(doc, append, geo, shown, slots == slot)
        doc["meshes"][0]["primitives"].append(
            {
                "attributes": attributes,
                "indices": len(doc["accessors"]) - 1,
                "material": len(doc["materials"]) - 1,
                "mode": 4,
            }
        )
    return doc, out, pointed


def slot_primitive(doc: dict, append, geo: Mesh, uv: np.ndarray | None, faces: np.ndarray) -> dict:
    """One slot's vertices (only those its ``faces`` (F,) bool use), their UVs when given and its
    indices, appended as accessors (the indices last); the primitive's attributes."""
    used = geo.faces[faces]
    verts, local = np.unique(used.reshape(-1), return_inverse=True)
    attributes = add_vertices(doc, append, geo.vertices[verts], None if uv is None else uv[verts])
    indices = np.ascontiguousarray(local, dtype=np.uint32)
    view = append(indices.tobytes(), target=34963)
    doc["accessors"].append(
        {"bufferView": view, "componentType": 5125, "count": len(indices), "type": "SCALAR"}
    )
    return attributes


def add_vertices(doc: dict, append, vertices: np.ndarray, uv: np.ndarray | None) -> dict:
    """Accessors of (V, 3) ``vertices`` and (V, 2) ``uv`` (v up, as the mesh holds them; None: none);
    the attributes of a primitive that reads them."""
    positions = np.ascontiguousarray(vertices, dtype=np.float32)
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
        tex = np.ascontiguousarray(np.stack([uv[:, 0], 1.0 - uv[:, 1]], 1), dtype=np.float32)
        view = append(tex.tobytes(), target=34962)
        doc["accessors"].append(
            {"bufferView": view, "componentType": 5126, "count": len(tex), "type": "VEC2"}
        )
        attributes["TEXCOORD_0"] = len(doc["accessors"]) - 1
    return attributes


def paint_looks(doc: dict, out: bytearray, result: TextureResult, pointed: Pointed) -> None:
    """Every look's channels on the ``pointed`` materials ({material: (surface, TEXCOORD set)}): the
    first look's on the materials themselves, each other's on copies named after it, and, for a job
    with variants, one ``KHR_materials_variants`` variant per look mapping every primitive that shows
    a pointed material. Geometry and the materials no look paints are stored once."""
    _, add_texture = appenders(doc, out)
    files = texture_files(result)
    materials = doc["materials"]
    per_look: dict[int, list[int]] = {m: [] for m in pointed}
    suffix = first_look_suffix(result)
    for j, look in enumerate(result.looks):
        for m, (surface, texcoord) in sorted(pointed.items()):
            mat = materials[m] if j == 0 else copy.deepcopy(materials[m])
            for name, texture in look.textures[surface].items():
                ch = channel(name)
                index = add_texture(texture, files[(j, surface, name)])
                # the bake used the raw TEXCOORD set: an old KHR_texture_transform does not apply
                set_path(mat, ch.gltf, {"index": index, **({"texCoord": texcoord} if texcoord else {})})
                if ch.gltf_factor is not None:
                    set_path(mat, ch.gltf_factor[0], copy.deepcopy(ch.gltf_factor[1]))
            if j:
                base = (mat.get("name") or f"material_{m}").removesuffix(suffix)
                mat["name"] = f"{base} ({look.name})"
                materials.append(mat)
            per_look[m].append(m if j == 0 else len(materials) - 1)
    if result.named_looks:
        add_variants(doc, [look.name for look in result.looks], per_look)


def add_variants(doc: dict, names: list[str], per_look: dict[int, list[int]]) -> None:
    """``KHR_materials_variants``: one variant per name, each primitive showing material ``m`` of
    ``per_look`` mapped to its look's copy, variant by variant. An input's own variants go (they would
    map primitives to looks this job does not have)."""
    for mesh in doc.get("meshes") or []:
        for prim in mesh.get("primitives") or []:
            (prim.get("extensions") or {}).pop(VARIANTS_EXT, None)
            if prim.get("extensions") == {}:
                del prim["extensions"]
            m = prim.get("material")
            if m in per_look:
                mappings = [{"material": mat, "variants": [v]} for v, mat in enumerate(per_look[m])]
                prim.setdefault("extensions", {})[VARIANTS_EXT] = {"mappings": mappings}
    doc.setdefault("extensions", {})[VARIANTS_EXT] = {"variants": [{"name": n} for n in names]}
    used = doc.setdefault("extensionsUsed", [])
    if VARIANTS_EXT not in used:
        used.append(VARIANTS_EXT)


def mesh_glb_bytes(mesh: Mesh, texture) -> bytes:
    """The GLB of ``mesh`` with one base colour ``texture`` ((3, T, T) or an (H, W, 3) image) at its
    UVs: a result of one look, written by :func:`glb_bytes`."""
    from engine.io.channels import BASE_COLOR
    from engine.io.result import Look

    return glb_bytes(TextureResult(mesh, [Look("default", "", 0, {JOB_UV: {BASE_COLOR: texture}})]))
