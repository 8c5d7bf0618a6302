"""The result every writer reads: a job's looks, each holding, per surface (the job's own UVs, a
scene's shared atlas, or a material slot in its own UVs), a set of named channels.

One naming scheme for the texture files of every format (:func:`texture_files`): ``texture``, then
the look (a job with variants), the slot (a material's name, ``atlas``), and the channel (none for the
base colour): ``texture[_LOOK][_SLOT][_CHANNEL].png``.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import torch

from engine.geometry.cameras import Camera
from engine.geometry.scene_uv import SceneUV
from engine.geometry.uv import UVReport
from engine.io.channels import BASE_COLOR
from engine.meshdata import Mesh

JOB_UV = "texture"  # the surface of the job's own UVs (``TextureResult.mesh.uv``): every flattened output
ATLAS = "atlas"  # a scene's shared atlas of the primitives it unwrapped (``SceneUV``'s atlas UVs)
SurfaceKey = int | str  # JOB_UV, ATLAS, or a material slot (its own UVs in the mesh as loaded)


@dataclass(frozen=True)
class Look:
    """One look of a job: its name, prompt and seed; ``textures`` {surface: {channel: (C, T, T)}}
    (float in [0, 1], or uint8 for a slot's); views: (N, 3, H, W) the decoded views that were baked;
    fill_views: (F, 3, H, W) or None."""

    name: str
    prompt: str
    seed: int
    textures: Mapping[SurfaceKey, Mapping[str, torch.Tensor]]
    views: torch.Tensor | None = None
    fill_views: torch.Tensor | None = None

    def texture(self, surface: SurfaceKey = JOB_UV, channel: str = BASE_COLOR) -> torch.Tensor:
        """One texture of the look: (C, T, T)."""
        return self.textures[surface][channel]

    def slots(self) -> dict[int, Mapping[str, torch.Tensor]]:
        """{material slot: its channels} of the slots textured in their own UVs."""
        return {k: v for k, v in self.textures.items() if isinstance(k, int)}


Kind = Literal["flat", "slots", "scene"]


@dataclass(frozen=True)
class TextureResult:
    """A textured mesh: what the pipeline returns and every writer reads.

    mesh: the mesh with the job's UVs (input coordinates and face order; its ``scene`` or ``obj`` as
    loaded). source: the mesh as loaded (its own UVs), or None. scene_uv: a scene's output UVs per
    primitive, or a multi-material OBJ's own UVs, or None. chosen_materials: the slots a ``materials``
    selection textured (the others keep their own), or None (all). looks: every look, the first being
    the job's prompt; named_looks: the job has variants (every file and material is named by its look).
    cameras: the N views (the last R are the references'); fill_cameras: the F fill views of the first
    look. metrics, timings (seconds per stage), uv_report, latent_texture_size, params, backend.
    reference_art: (R, 3, H, W) each reference's art as aligned in its view, or None.
    """

    mesh: Mesh
    looks: list[Look]
    named_looks: bool = False
    source: Mesh | None = None
    scene_uv: SceneUV | None = None
    chosen_materials: frozenset[int] | None = None
    cameras: list[Camera] = field(default_factory=list)
    fill_cameras: list[Camera] = field(default_factory=list)
    metrics: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)
    uv_report: UVReport | None = None
    latent_texture_size: int = 0
    params: object = None  # engine.params.TextureParams
    backend: dict = field(default_factory=dict)
    reference_art: torch.Tensor | None = None

    @property
    def texture(self) -> torch.Tensor:
        """The first look's base colour on the job's UVs: (3, T, T)."""
        return self.looks[0].texture()

    @property
    def views(self) -> torch.Tensor:
        """The first look's decoded views: (N, 3, H, W)."""
        return self.looks[0].views

    @property
    def fill_views(self) -> torch.Tensor | None:
        return self.looks[0].fill_views

    @property
    def kind(self) -> Kind:
        """How the outputs hold it: ``scene`` (an edit of the input glTF: materials in their own UVs
        and the atlas), ``slots`` (an OBJ's slots, each its own texture at its own UVs) or ``flat``
        (one mesh on the job's UVs)."""
        if self.mesh.scene is not None and self.scene_uv is not None:
            return "scene"
        if self.mesh.obj is not None and self.source is not None and self.looks[0].slots():
            return "slots"
        return "flat"

    @property
    def channels(self) -> list[str]:
        """The channels every surface of every look holds, base colour first."""
        first = next(iter(self.looks[0].textures.values()))
        return sorted(first, key=lambda c: (c != BASE_COLOR, c))

    def kept(self) -> frozenset[int]:
        """The slots a ``materials`` selection left as they came in (none without a selection)."""
        if self.chosen_materials is None:
            return frozenset()
        count = len((self.source or self.mesh).materials)
        return frozenset(range(count)) - self.chosen_materials

    def slot_name(self, surface: SurfaceKey) -> str | None:
        """A surface's name in file names: None for the job's UVs, ``atlas``, or the material's name."""
        if surface == JOB_UV:
            return None
        if surface == ATLAS:
            return ATLAS
        if self.mesh.scene is not None:
            return self.mesh.scene.material_names.get(surface) or f"material_{surface}"
        materials = (self.source or self.mesh).materials
        return materials[surface].name if 0 <= surface < len(materials) else f"material_{surface}"


def texture_name(look: str | None = None, slot: str | None = None, channel: str = BASE_COLOR) -> str:
    """``texture[_LOOK][_SLOT][_CHANNEL].png``: a slot's name reduced to letters, digits, ``-`` and
    ``_``; no suffix for the base colour."""
    parts = ["texture"]
    if look:
        parts.append(look)
    if slot is not None:
        parts.append(re.sub(r"[^A-Za-z0-9_-]+", "-", slot).strip("-") or "material")
    if channel != BASE_COLOR:
        parts.append(channel)
    return "_".join(parts) + ".png"


def object_name(mesh: Mesh) -> str:
    """The input's object name: an OBJ's first ``o`` name, else the mesh's own (its file's stem)."""
    objects = [o for o in getattr(mesh.obj, "objects", ()) if o]
    return objects[0] if objects else (mesh.name or "mesh")


def slot_of_faces(mesh: Mesh) -> np.ndarray:
    """(F,) each face's material slot (0 for a mesh of one)."""
    if len(mesh.materials) > 1:
        return np.asarray(mesh.face_material, np.int64)
    return np.zeros(mesh.num_faces, np.int64)


TextureKey = tuple[int, SurfaceKey, str]  # (look index, surface, channel); KEPT: a kept slot's own image
KEPT = -1  # the "look" of a slot's own image that a ``materials`` selection kept


def texture_files(result: TextureResult) -> dict[TextureKey, str]:
    """The file name of every texture of ``result``, the same in every format (each writer takes the
    ones it holds): a texture that several slots share (one tensor) has one file, named after the
    first slot; a kept slot's own image is ``(KEPT, slot, BASE_COLOR)``; two names that reduce alike
    are told apart by a number."""
    names: dict[TextureKey, str] = {}
    by_tensor: dict[int, str] = {}
    taken: set[str] = set()

    def allocate(name: str) -> str:
        stem, i = name.removesuffix(".png"), 1
        while name in taken:
            i += 1
            name = f"{stem}_{i}.png"
        taken.add(name)
        return name

    materials = (result.source or result.mesh).materials
    for slot in sorted(result.kept()):
        if 0 <= slot < len(materials) and materials[slot].image is not None:
            names[(KEPT, slot, BASE_COLOR)] = allocate(texture_name(None, materials[slot].name))
    for j, look in enumerate(result.looks):
        look_name = look.name if result.named_looks else None
        for surface in sorted(look.textures, key=_surface_order):
            for ch, tensor in look.textures[surface].items():
                name = by_tensor.get(id(tensor))
                if name is None:
                    name = allocate(texture_name(look_name, result.slot_name(surface), ch))
                    by_tensor[id(tensor)] = name
                names[(j, surface, ch)] = name
    return names


def _surface_order(surface: SurfaceKey) -> tuple[int, int]:
    if surface == JOB_UV:
        return (0, 0)
    if surface == ATLAS:
        return (1, 0)
    return (2, int(surface))
