"""The add-on's settings: the server and API key in its preferences (Blender's user preferences, never
the .blend), the job's parameters on the scene, a per-material "texture it" flag, and the job's state
as the panel shows it."""

from __future__ import annotations

import bpy
from bpy.props import (
    BoolProperty,
    CollectionProperty,
    EnumProperty,
    FloatProperty,
    IntProperty,
    PointerProperty,
    StringProperty,
)

QUALITIES = [
    ("draft", "Draft", "20 steps, 6 views at 256 px: previews"),
    ("standard", "Standard", "the paper's settings: 50 steps, 8 views at 512 px"),
    ("high", "High", "75 steps, 16 views, a 2048 texture: final assets"),
]


class MeshtexPreferences(bpy.types.AddonPreferences):
    bl_idname = __package__

    server_url: StringProperty(name="Server", default="http://127.0.0.1:8000", description="the meshtex API")
    api_key: StringProperty(
        name="API key", subtype="PASSWORD", default="", description="sent as a bearer token; kept here only"
    )

    def draw(self, context):
        self.layout.prop(self, "server_url")
        self.layout.prop(self, "api_key")


class MeshtexVariant(bpy.types.PropertyGroup):
    name: StringProperty(
        name="Name", default="look", description="the look's name (letters, digits, - and _)"
    )
    prompt: StringProperty(name="Prompt", default="", description="the look's prompt")


class MeshtexSettings(bpy.types.PropertyGroup):
    prompt: StringProperty(name="Prompt", default="", description="what the texture shows")
    negative_prompt: StringProperty(name="Negative", default="", description="what it must not show")
    quality: EnumProperty(name="Quality", items=QUALITIES, default="standard")
    seed: IntProperty(name="Seed", default=-1, min=-1, description="-1: the server picks one")
    variants: CollectionProperty(type=MeshtexVariant)
    variant_index: IntProperty(default=0)
    as_collection: BoolProperty(
        name="Import as a new collection",
        default=False,
        description="leave the objects as they are and import the textured result beside them",
    )
    extra_params: StringProperty(
        name="Extra parameters", default="", description='more job parameters as JSON, e.g. {"steps": 30}'
    )
    # the job, as the panel shows it
    status: StringProperty(default="")
    stage: StringProperty(default="")
    job_id: StringProperty(default="")
    progress: FloatProperty(default=0.0, min=0.0, max=1.0, subtype="FACTOR")
    eta: StringProperty(default="")
    error_code: StringProperty(default="")
    error_message: StringProperty(default="")


CLASSES = (MeshtexPreferences, MeshtexVariant, MeshtexSettings)


def register() -> None:
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.Scene.meshtex = PointerProperty(type=MeshtexSettings)
    bpy.types.Material.meshtex_texture = BoolProperty(
        name="Texture", default=True, description="meshtex textures this material (the job's materials)"
    )


def unregister() -> None:
    del bpy.types.Material.meshtex_texture
    del bpy.types.Scene.meshtex
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)


def preferences(context) -> MeshtexPreferences:
    return context.preferences.addons[__package__].preferences
