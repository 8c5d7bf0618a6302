"""Drive the meshtex add-on in Blender as an artist would: install its zip in a factory-settings session,
make a two-material object, texture one material against a server, cancel a second job while the
server holds it, and meet a server error. Blender has no event loop here (the ``bpy`` module), so the
script calls the add-on's timer itself, as Blender would every half second.

    tools/bpy-venv/bin/python tests/tools/blender_addon.py ZIP SERVER API_KEY HOLD_FILE PARAMS_JSON

Prints one line ``ADDON_JSON: {...}``: what the object, its slots and the panel showed after each job.
"""

from __future__ import annotations

import json
import os
import sys
import time

import bpy

MARKER = "ADDON_JSON: "


def run_jobs(tick, settings, until=None, timeout: float = 120.0) -> None:
    """Tick the add-on's timer until the job ends (or ``until`` holds); what Blender's loop would do."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if tick() is None or (until is not None and until(settings)):
            return
        time.sleep(0.1)
    raise SystemExit(f"the job did not end: {settings.status} {settings.stage}")


def _images(mat) -> list:
    return (
        [n.image for n in mat.node_tree.nodes if n.type == "TEX_IMAGE" and n.image] if mat.node_tree else []
    )


def state(obj, settings) -> dict:
    slots = []
    for slot in obj.material_slots:
        mat = slot.material
        images = (
            [n.image.name for n in mat.node_tree.nodes if n.type == "TEX_IMAGE" and n.image] if mat else []
        )
        slots.append(
            {
                "material": mat.name if mat else None,
                "pointer": mat.as_pointer() if mat else 0,
                "images": images,
            }
        )
    return {
        "name": obj.name,
        "matrix": [list(row) for row in obj.matrix_world],
        "modifiers": [m.name for m in obj.modifiers],
        "slots": slots,
        "status": settings.status,
        "error_code": settings.error_code,
        "error_message": settings.error_message,
        "job_id": settings.job_id,
        "objects": sorted(o.name for o in bpy.data.objects),
    }


def main() -> int:
    zip_path, server, key, hold, extra = (
        sys.argv[sys.argv.index("--") + 1 :] if "--" in sys.argv else sys.argv[1:]
    )
    bpy.ops.wm.read_factory_settings(use_empty=True)
    result = bpy.ops.extensions.package_install_files(
        filepath=zip_path, repo="user_default", enable_on_install=True
    )
    assert "FINISHED" in result, result
    addon = sys.modules["bl_ext.user_default.meshtex"]
    prefs = bpy.context.preferences.addons["bl_ext.user_default.meshtex"].preferences
    prefs.server_url, prefs.api_key = server, key

    bpy.ops.mesh.primitive_uv_sphere_add(
        segments=16, ring_count=8, location=(1.0, 2.0, 3.0), rotation=(0.3, 0.0, 0.5)
    )
    obj = bpy.context.active_object
    obj.name, obj.scale = "Donut", (1.0, 2.0, 1.0)
    for name, colour in (("Paint", (0.8, 0.8, 0.8, 1.0)), ("Rubber", (0.05, 0.05, 0.05, 1.0))):
        mat = bpy.data.materials.new(name)
        mat.use_nodes = True
        mat.node_tree.nodes["Principled BSDF"].inputs["Base Color"].default_value = colour
        obj.data.materials.append(mat)
    for poly in obj.data.polygons:
        poly.material_index = 1 if poly.center.z < 0 else 0
    obj.modifiers.new("Bevel", "BEVEL")
    bpy.data.materials["Rubber"].meshtex_texture = False  # only the paint is textured

    settings = bpy.context.scene.meshtex
    settings.prompt, settings.quality, settings.seed, settings.extra_params = "a red donut", "draft", 7, extra
    bpy.ops.meshtex.variant_add()
    settings.variants[0].name, settings.variants[0].prompt = "blue", "a blue donut"
    report = {"blender": bpy.app.version_string, "before": state(obj, settings)}

    # 1. a job: the paint comes back textured, the rest of the object as it was
    assert "FINISHED" in bpy.ops.meshtex.texture_selected()
    run_jobs(addon.ops.tick, settings)
    report["textured"] = state(obj, settings)
    scene = bpy.data.scenes[0]
    report["variants"] = [v.name for v in getattr(scene, "gltf2_KHR_materials_variants_variants", [])]
    report["variant_entries"] = [
        {"slot": e.material_slot_index, "material": e.material.name if e.material else None}
        for e in getattr(obj.data, "gltf2_variant_mesh_data", [])
    ]

    packed = [
        i.packed_file is not None for s in obj.material_slots if s.material for i in _images(s.material)
    ]
    report["images_packed"] = packed  # saved inside the .blend
    scene.gltf2_active_variant = 1  # the glTF add-on's own "Display Variant"
    bpy.ops.scene.gltf2_display_variant()
    report["displayed_blue"] = [s.material.name for s in obj.material_slots]
    scene.gltf2_active_variant = 0
    bpy.ops.scene.gltf2_display_variant()

    # 2. a job held by the server in its diffusion, and canceled from the panel
    with open(hold + ".part", "w") as fh:
        fh.write("diffuse")
    os.replace(hold + ".part", hold)
    try:
        assert "FINISHED" in bpy.ops.meshtex.texture_selected()
        run_jobs(addon.ops.tick, settings, until=lambda s: s.stage == "diffuse")
        report["held"] = settings.stage
        assert "FINISHED" in bpy.ops.meshtex.cancel()
        run_jobs(addon.ops.tick, settings)
    finally:
        os.remove(hold)
    report["canceled"] = state(obj, settings)

    # 3. a job the server refuses: its code and message on the panel
    settings.extra_params = json.dumps({**json.loads(extra), "steps": 0})
    assert "FINISHED" in bpy.ops.meshtex.texture_selected()
    run_jobs(addon.ops.tick, settings)
    report["refused"] = state(obj, settings)

    # 4. the result as a new collection beside the object, which stays as it was
    settings.extra_params, settings.as_collection = extra, True
    assert "FINISHED" in bpy.ops.meshtex.texture_selected()
    run_jobs(addon.ops.tick, settings)
    report["collection"] = state(obj, settings)
    report["collections"] = {c.name: sorted(o.name for o in c.objects) for c in bpy.data.collections}
    print(MARKER + json.dumps(report), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
