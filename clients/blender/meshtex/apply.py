"""The scene's side of a job: the selected objects out through Blender's glTF exporter, and the textured
result in through its importer, either onto the original objects (the chosen materials' slots take the
textured materials, and the variants) or as a new collection beside them. The server keeps the names of
nodes and materials, so while the result is imported the originals step aside under temporary names:
each copy then has its original's exact name."""

from __future__ import annotations

import os
import tempfile

import bpy

ASIDE = "meshtex-aside-"  # the originals' temporary names while the result is imported


class ApplyError(Exception):
    """The selection cannot go as asked (the panel shows why)."""


def selected_meshes(context) -> list:
    return [o for o in context.selected_objects if o.type == "MESH"]


def materials_of(objects) -> list:
    """The materials in the objects' slots, each once, in slot order."""
    seen, out = set(), []
    for obj in objects:
        for slot in obj.material_slots:
            if slot.material is not None and slot.material.name not in seen:
                seen.add(slot.material.name)
                out.append(slot.material)
    return out


def chosen_materials(objects) -> list[str] | None:
    """The ``materials`` parameter: the names of the chosen materials, or None when all are chosen."""
    mats = materials_of(objects)
    chosen = [m.name for m in mats if m.meshtex_texture]
    if mats and not chosen:
        raise ApplyError("no material is chosen to texture: tick at least one")
    return None if len(chosen) == len(mats) else chosen


def export_selection(context, as_collection: bool) -> bytes:
    """The selected mesh objects as a GLB (modifiers applied, UVs, materials and their names kept)."""
    objects = selected_meshes(context)
    if not objects:
        raise ApplyError("select the mesh objects to texture")
    if not as_collection:
        bare = [o.name for o in objects if not o.data.uv_layers]
        if bare:
            raise ApplyError(
                f"{', '.join(bare)} has no UV map: add one (UV > Smart UV Project) or import the result "
                "as a new collection"
            )
    if context.mode != "OBJECT":
        bpy.ops.object.mode_set(mode="OBJECT")
    folder = tempfile.mkdtemp(prefix="meshtex-")
    path = os.path.join(folder, "selection.glb")
    try:
        result = bpy.ops.export_scene.gltf(
            filepath=path, use_selection=True, export_format="GLB", export_extras=False, export_apply=True,
            export_texcoords=True, export_normals=True, export_materials="EXPORT", export_animations=False,
        )  # fmt: skip
        if "FINISHED" not in result:
            raise ApplyError(f"Blender's glTF export failed: {result}")
        with open(path, "rb") as fh:
            return fh.read()
    finally:
        _remove(folder)


def import_result(glb: bytes) -> list:
    """Import the textured GLB; the objects it made."""
    folder = tempfile.mkdtemp(prefix="meshtex-")
    path = os.path.join(folder, "result.glb")
    with open(path, "wb") as fh:
        fh.write(glb)
    before = set(bpy.data.objects)
    view_layer = bpy.context.view_layer
    selected, active = [o for o in before if o.select_get()], view_layer.objects.active
    try:
        result = bpy.ops.import_scene.gltf(filepath=path)
    finally:
        _remove(folder)
        for obj in bpy.data.objects:  # the selection as the artist left it
            obj.select_set(obj in selected)
        view_layer.objects.active = active
    if "FINISHED" not in result:
        raise ApplyError(f"Blender's glTF import failed: {result}")
    for image in bpy.data.images:
        if image.packed_file is None and image.filepath and image.filepath.startswith(folder):
            image.pack()
    return [o for o in bpy.data.objects if o not in before]


def onto_originals(glb: bytes, names: list[str], job_id: str) -> dict[str, list[str]]:
    """Import the result and give each original object (``names``: the objects sent) the textured
    materials of its copy, slot by slot, where the original's material was textured; copy the copy's
    glTF variants; remove the copies. Returns {object: [its slots' materials now]}."""
    originals = [bpy.data.objects[n] for n in names if n in bpy.data.objects]
    materials = materials_of(originals)
    own = {x.as_pointer(): x.name for x in [*originals, *materials]}
    for k, item in enumerate([*originals, *materials]):
        item.name = f"{ASIDE}{k}"
    done: dict[str, list[str]] = {}
    try:
        new = import_result(glb)
        copies = {o.name: o for o in new}
        imported = {s.material for o in new for s in o.material_slots if s.material is not None}
        for original in originals:
            copy = copies.get(own[original.as_pointer()])
            if copy is None or copy.type != "MESH":
                continue
            textured = {
                s.material.name: s.material
                for s in copy.material_slots
                if s.material and _has_image(s.material)
            }
            slot_of = {}  # the copy's slot index -> the original's
            names = [
                own.get(m.material.as_pointer()) if m.material else None for m in original.material_slots
            ]
            for i, slot in enumerate(copy.material_slots):
                if slot.material is not None and slot.material.name in names:
                    slot_of[i] = names.index(slot.material.name)
            for mine in original.material_slots:
                name = own.get(mine.material.as_pointer()) if mine.material else None
                if name in textured:
                    mine.material = textured[name]
            _copy_variants(copy.data, original.data, slot_of)
        for copy in new:
            data = copy.data if copy.type == "MESH" else None
            bpy.data.objects.remove(copy, do_unlink=True)
            if data is not None and data.users == 0:
                bpy.data.meshes.remove(data)
        in_variants = {e.material for m in bpy.data.meshes for e in getattr(m, "gltf2_variant_mesh_data", [])}
        for mat in imported:
            if mat.users == 0 and mat not in in_variants:  # a copy of a material that kept its own
                bpy.data.materials.remove(mat)
            else:
                mat.name = f"{mat.name} (meshtex {job_id[:8]})"
    finally:
        for item in [*originals, *materials]:
            item.name = own[item.as_pointer()]
    for original in originals:
        done[original.name] = [s.material.name if s.material else "" for s in original.material_slots]
    return done


def as_new_collection(new_objects: list, job_id: str) -> str:
    """Move the imported objects into a collection of their own; its name."""
    coll = bpy.data.collections.new(f"meshtex {job_id[:8]}")
    bpy.context.scene.collection.children.link(coll)
    for obj in new_objects:
        for parent in list(obj.users_collection):
            parent.objects.unlink(obj)
        coll.objects.link(obj)
    return coll.name


def _copy_variants(src, dst, slot_of: dict[int, int]) -> None:
    """The glTF add-on's KHR_materials_variants data of mesh ``src``, onto ``dst``'s slots."""
    if not hasattr(src, "gltf2_variant_mesh_data"):
        return
    for entry in src.gltf2_variant_mesh_data:
        if entry.material_slot_index not in slot_of:
            continue
        new = dst.gltf2_variant_mesh_data.add()
        new.material_slot_index = slot_of[entry.material_slot_index]
        new.material = entry.material
        for v in entry.variants:
            new.variants.add().variant.variant_idx = v.variant.variant_idx
    for entry in getattr(src, "gltf2_variant_default_materials", []):
        if entry.material_slot_index in slot_of:
            new = dst.gltf2_variant_default_materials.add()
            new.material_slot_index = slot_of[entry.material_slot_index]
            new.default_material = entry.default_material


def _has_image(material) -> bool:
    tree = material.node_tree if material.use_nodes else None
    return tree is not None and any(n.type == "TEX_IMAGE" and n.image is not None for n in tree.nodes)


def _remove(folder: str) -> None:
    for name in os.listdir(folder):
        os.remove(os.path.join(folder, name))
    os.rmdir(folder)
