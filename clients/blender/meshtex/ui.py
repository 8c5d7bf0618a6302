"""The sidebar panel (3D view > N > meshtex): the prompt and its options, the materials to texture, the
variants, Texture selected, and the job's stage, progress, ETA, Cancel and error."""

from __future__ import annotations

import bpy

from . import ops
from .props import preferences


class MESHTEX_UL_variants(bpy.types.UIList):
    def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index):
        row = layout.row(align=True)
        row.prop(item, "name", text="", emboss=False)
        row.prop(item, "prompt", text="")


class MESHTEX_PT_panel(bpy.types.Panel):
    bl_label = "meshtex"
    bl_idname = "MESHTEX_PT_panel"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "meshtex"

    def draw(self, context):
        layout, settings = self.layout, context.scene.meshtex
        if not preferences(context).server_url:
            layout.label(text="Set the server in the add-on's preferences", icon="ERROR")
        col = layout.column()
        col.prop(settings, "prompt")
        col.prop(settings, "negative_prompt")
        row = col.row()
        row.prop(settings, "quality")
        row.prop(settings, "seed")

        obj = context.active_object
        box = layout.box()
        box.label(text="Materials to texture")
        if obj is not None and obj.type == "MESH" and obj.material_slots:
            for slot in obj.material_slots:
                if slot.material is not None:
                    box.prop(slot.material, "meshtex_texture", text=slot.material.name)
        else:
            box.label(text="(the object's own: it has no material slots)")

        box = layout.box()
        box.label(text="Variants")
        row = box.row()
        row.template_list("MESHTEX_UL_variants", "", settings, "variants", settings, "variant_index", rows=2)
        buttons = row.column(align=True)
        buttons.operator("meshtex.variant_add", icon="ADD", text="")
        buttons.operator("meshtex.variant_remove", icon="REMOVE", text="")

        col = layout.column()
        col.prop(settings, "as_collection")
        col.prop(settings, "extra_params")
        running = ops.current() is not None
        row = layout.row(align=True)
        row.operator("meshtex.texture_selected", icon="TEXTURE")
        if running:
            row.operator("meshtex.cancel", icon="CANCEL")
        if settings.status:
            box = layout.box()
            box.label(
                text=f"{settings.status} {settings.stage}".strip()
                + (f", {settings.eta} left" if settings.eta else "")
            )
            if running:
                box.progress(factor=settings.progress, text=f"{int(100 * settings.progress)}%")
            if settings.error_code:
                box.label(text=f"[{settings.error_code}]", icon="ERROR")
                for line in _wrap(settings.error_message, 48):
                    box.label(text=line)


def _wrap(text: str, width: int) -> list[str]:
    lines, line = [], ""
    for word in text.split():
        if len(line) + len(word) + 1 > width and line:
            lines.append(line)
            line = word
        else:
            line = f"{line} {word}".strip()
    return lines + ([line] if line else [])


CLASSES = (MESHTEX_UL_variants, MESHTEX_PT_panel)


def register() -> None:
    for cls in CLASSES:
        bpy.utils.register_class(cls)


def unregister() -> None:
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
