"""meshtex for Blender: texture the selected objects from a prompt on a meshtex server, and get the
textured materials back onto the same objects (or as a new collection)."""

from __future__ import annotations

from . import ops, props, ui

MODULES = (props, ops, ui)


def register() -> None:
    for module in MODULES:
        module.register()


def unregister() -> None:
    for module in reversed(MODULES):
        module.unregister()
