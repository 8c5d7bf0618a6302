"""Import a GLB in Blender and report its KHR_materials_variants, switching to each variant in turn.

Runs inside Blender's Python: the ``bpy`` module from PyPI (``tools/bpy-venv/bin/python``, installed by
``scripts/bootstrap.sh --dev``) or a Blender binary (``blender -b --factory-startup -P THIS -- FILE``).

    tools/bpy-venv/bin/python tests/tools/blender_variants.py model.glb

Prints one line ``VARIANTS_JSON: {...}`` with the Blender version, the variant names in the file's order
and, for the materials as imported and after displaying each variant (the glTF add-on's own "Display
Variant" operator), each mesh object's material slots: the material's name and its base colour image
(name, size and a SHA-256 of its pixels).
"""

from __future__ import annotations

import hashlib
import json
import sys

import bpy

MARKER = "VARIANTS_JSON: "


def _args() -> list[str]:
    argv = sys.argv
    return argv[argv.index("--") + 1 :] if "--" in argv else argv[1:]


def _upstream_image(socket, seen: set) -> bpy.types.Image | None:
    """The first image texture feeding ``socket``, through any mix, multiply or vertex-colour nodes."""
    for link in socket.links:
        node = link.from_node
        if node.as_pointer() in seen:
            continue
        seen.add(node.as_pointer())
        if node.type == "TEX_IMAGE" and node.image is not None:
            return node.image
        for inp in node.inputs:
            image = _upstream_image(inp, seen)
            if image is not None:
                return image
    return None


def _base_color_image(material: bpy.types.Material | None) -> bpy.types.Image | None:
    if material is None or not material.use_nodes or material.node_tree is None:
        return None
    for node in material.node_tree.nodes:
        if node.type == "BSDF_PRINCIPLED":
            return _upstream_image(node.inputs["Base Color"], set())
    return None


def _image_digest(image: bpy.types.Image) -> str:
    if image.packed_file is not None:
        return hashlib.sha256(bytes(image.packed_file.data)).hexdigest()
    pixels = [0.0] * (image.size[0] * image.size[1] * image.channels)
    image.pixels.foreach_get(pixels)
    return hashlib.sha256(json.dumps([round(p, 4) for p in pixels]).encode()).hexdigest()


def _slots() -> dict[str, list[dict]]:
    out: dict[str, list[dict]] = {}
    for obj in sorted((o for o in bpy.data.objects if o.type == "MESH"), key=lambda o: o.name):
        slots = []
        for index, slot in enumerate(obj.material_slots):
            material = slot.material
            image = _base_color_image(material)
            slots.append(
                {
                    "slot": index,
                    "material": material.name if material else None,
                    "base_color_image": image.name if image else None,
                    "image_size": list(image.size) if image else None,
                    "image_sha256": _image_digest(image) if image else None,
                }
            )
        out[obj.name] = slots
    return out


def main() -> int:
    args = _args()
    if len(args) != 1:
        print("usage: blender_variants.py FILE.glb", file=sys.stderr)
        return 2
    bpy.ops.wm.read_factory_settings(use_empty=True)
    if "io_scene_gltf2" not in bpy.context.preferences.addons:
        import addon_utils  # Blender's own module, importable once bpy is

        addon_utils.enable("io_scene_gltf2", default_set=True)
    result = bpy.ops.import_scene.gltf(filepath=args[0])
    if "FINISHED" not in result:
        print(f"glTF import failed: {result}", file=sys.stderr)
        return 1
    scene = bpy.data.scenes[0]
    variants = list(getattr(scene, "gltf2_KHR_materials_variants_variants", []))
    report = {
        "blender": bpy.app.version_string,
        "variants": [v.name for v in variants],
        "imported": _slots(),
        "displayed": {},
    }
    for index, variant in enumerate(variants):
        scene.gltf2_active_variant = index
        if "FINISHED" not in bpy.ops.scene.gltf2_display_variant():
            print(f"could not display variant {variant.name!r}", file=sys.stderr)
            return 1
        report["displayed"][variant.name] = _slots()
    sys.stdout.flush()
    print(MARKER + json.dumps(report), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
