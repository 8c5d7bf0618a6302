"""The add-on's operators: Texture selected (export, submit, follow in a timer, apply), Cancel, and the
variants list's add and remove. The job's network work runs in a thread (:mod:`.jobs`); a timer on
Blender's main thread (:func:`tick`) shows its progress and applies its result, so Blender stays
responsive meanwhile."""

from __future__ import annotations

import json

import bpy

from . import apply
from .client import Client
from .jobs import JobRun, Snapshot
from .props import preferences

TICK_S = 0.5
_current: dict = {"run": None, "scene": None, "objects": []}  # the job, its scene, the objects sent


def current() -> JobRun | None:
    return _current["run"]


def job_params(settings, objects) -> dict:
    """The job's parameters from the panel (:class:`.props.MeshtexSettings`) and the selection."""
    params: dict = {"prompt": settings.prompt, "quality": settings.quality, "outputs": ["glb"]}
    if settings.negative_prompt:
        params["negative_prompt"] = settings.negative_prompt
    if settings.seed >= 0:
        params["seed"] = settings.seed
    chosen = apply.chosen_materials(objects)
    if chosen is not None:
        params["materials"] = chosen
    if settings.variants:
        looks = [{"name": "default", "prompt": settings.prompt}] if settings.prompt else []
        looks += [{"name": v.name, "prompt": v.prompt} for v in settings.variants]
        params["variants"] = looks
        params.pop("prompt")
    if settings.extra_params.strip():
        try:
            extra = json.loads(settings.extra_params)
        except ValueError as exc:
            raise apply.ApplyError(f"extra parameters are not JSON: {exc}") from None
        if not isinstance(extra, dict):
            raise apply.ApplyError('extra parameters are a JSON object, e.g. {"steps": 30}')
        params.update(extra)
    return params


def show(settings, snap: Snapshot) -> None:
    """The job's state on the panel's properties and the status bar."""
    settings.status, settings.stage, settings.job_id = snap.status, snap.stage, snap.job_id
    settings.progress = snap.fraction
    settings.eta = f"{snap.eta_s:.0f} s" if snap.eta_s is not None else ""
    settings.error_code, settings.error_message = snap.code, snap.message
    text = None
    if not snap.ended:
        text = f"meshtex: {snap.stage or snap.status} {int(100 * snap.fraction)}%"
        if settings.eta:
            text += f", {settings.eta} left"
    workspace = getattr(bpy.context, "workspace", None)
    if workspace is not None:
        workspace.status_text_set(text)
    for window in getattr(bpy.context.window_manager, "windows", []):
        for area in window.screen.areas:
            if area.type == "VIEW_3D":
                area.tag_redraw()


def tick() -> float | None:
    """The timer: show the job's progress; when it has ended, apply its result (or show its error).
    Returns the seconds to the next tick, None when the job is done (Blender's timer protocol)."""
    run, scene = _current["run"], _current["scene"]
    if run is None or scene is None:
        return None
    try:
        settings = scene.meshtex
    except ReferenceError:  # the scene was deleted meanwhile: the job goes on on the server
        _current["run"] = None
        return None
    snap = run.snapshot()
    if not snap.ended:
        show(settings, snap)
        return TICK_S
    _current["run"] = None
    if snap.status == "succeeded":
        try:
            if settings.as_collection:
                apply.as_new_collection(apply.import_result(snap.result), snap.job_id)
            else:
                apply.onto_originals(snap.result, _current["objects"], snap.job_id)
        except apply.ApplyError as exc:
            snap = Snapshot(status="failed", job_id=snap.job_id, code="import_failed", message=str(exc))
        except Exception as exc:  # a timer that raises is dropped by Blender: the panel shows it instead
            why = f"{type(exc).__name__}: {exc}"
            snap = Snapshot(status="failed", job_id=snap.job_id, code="import_failed", message=why)
    show(settings, snap)
    return None


class MESHTEX_OT_texture_selected(bpy.types.Operator):
    """Texture the selected objects on the meshtex server"""

    bl_idname = "meshtex.texture_selected"
    bl_label = "Texture selected"
    bl_options = {"REGISTER"}  # noqa: RUF012 - Blender reads it as a class attribute

    @classmethod
    def poll(cls, context):
        return current() is None and any(o.type == "MESH" for o in context.selected_objects)

    def execute(self, context):
        settings = context.scene.meshtex
        prefs = preferences(context)
        if not prefs.server_url:
            self.report({"ERROR"}, "set the server in the add-on's preferences")
            return {"CANCELLED"}
        if not settings.prompt and not settings.variants:
            self.report({"ERROR"}, "give a prompt (or variants)")
            return {"CANCELLED"}
        objects = apply.selected_meshes(context)
        try:
            params = job_params(settings, objects)
            glb = apply.export_selection(context, settings.as_collection)
        except apply.ApplyError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        name = (objects[0].name if len(objects) == 1 else "selection") + ".glb"
        run = JobRun(Client(prefs.server_url, prefs.api_key), glb, name, params).start()
        _current.update(run=run, scene=context.scene, objects=[o.name for o in objects])
        show(settings, run.snapshot())
        bpy.app.timers.register(tick, first_interval=TICK_S)
        return {"FINISHED"}


class MESHTEX_OT_cancel(bpy.types.Operator):
    """Cancel the job on the server"""

    bl_idname = "meshtex.cancel"
    bl_label = "Cancel"

    @classmethod
    def poll(cls, context):
        return current() is not None

    def execute(self, context):
        current().cancel()
        return {"FINISHED"}


class MESHTEX_OT_variant_add(bpy.types.Operator):
    """Add a look: a name and its prompt"""

    bl_idname = "meshtex.variant_add"
    bl_label = "Add variant"

    def execute(self, context):
        settings = context.scene.meshtex
        v = settings.variants.add()
        v.name = f"look{len(settings.variants)}"
        settings.variant_index = len(settings.variants) - 1
        return {"FINISHED"}


class MESHTEX_OT_variant_remove(bpy.types.Operator):
    """Remove the chosen look"""

    bl_idname = "meshtex.variant_remove"
    bl_label = "Remove variant"

    @classmethod
    def poll(cls, context):
        return len(context.scene.meshtex.variants) > 0

    def execute(self, context):
        settings = context.scene.meshtex
        settings.variants.remove(settings.variant_index)
        settings.variant_index = max(0, min(settings.variant_index, len(settings.variants) - 1))
        return {"FINISHED"}


CLASSES = (MESHTEX_OT_texture_selected, MESHTEX_OT_cancel, MESHTEX_OT_variant_add, MESHTEX_OT_variant_remove)


def register() -> None:
    for cls in CLASSES:
        bpy.utils.register_class(cls)


def unregister() -> None:
    if bpy.app.timers.is_registered(tick):
        bpy.app.timers.unregister(tick)
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
