"""A job's materials: the ``materials`` selection (one value for the whole job: the chosen materials and
the faces they cover), each face's material, and what the bake bakes per material."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from engine.geometry.scene_uv import SceneUV
from engine.meshdata import Mesh


def face_materials(mesh: Mesh) -> np.ndarray:
    """(F,) int64: each face's material as the materials report numbers them: a glTF scene's material
    index (-1: none), else the mesh's own slot (an OBJ's ``usemtl`` order)."""
    if mesh.scene is None:
        return np.asarray(mesh.face_material, np.int64)
    out = np.full(mesh.num_faces, -1, np.int64)
    for m in mesh.scene.materials:
        out[mesh.scene.material_faces(m)] = m
    return out


@dataclass(frozen=True)
class MaterialSelection:
    """A job's ``materials`` selection, made once from the mesh and carried through every stage.

    face_material: (F,) int64, each face's material (:func:`face_materials`).
    chosen: the material indices the job textures, or None (all of them). faces: (F,) bool, the chosen
    materials' faces, or None (all faces)."""

    face_material: np.ndarray
    chosen: frozenset[int] | None = None
    faces: np.ndarray | None = None

    @classmethod
    def of(cls, mesh: Mesh, chosen: frozenset[int] | set[int] | None) -> MaterialSelection:
        face_material = face_materials(mesh)
        if chosen is None:
            return cls(face_material)
        chosen = frozenset(chosen)
        return cls(face_material, chosen, np.isin(face_material, sorted(chosen)))

    @property
    def kept(self) -> np.ndarray | None:
        """(F,) bool, the faces that keep their own materials, or None when none do."""
        if self.faces is None or self.faces.all():
            return None
        return ~self.faces


def material_sources(
    mesh: Mesh, plan: SceneUV, chosen: frozenset[int] | set[int] | None
) -> tuple[dict[int, str], Callable[[int], np.ndarray], Callable[[int], str]]:
    """What :func:`engine.pipeline.bake.bake_scene` bakes per material: {material: name}, each
    material's faces (F,) bool, and why a material with faces got no texture (its primitives' UV
    reasons, or for an OBJ slot the selection or its missing UVs)."""
    scene = mesh.scene
    if scene is not None:
        names = {m: scene.material_names.get(m, str(m)) for m in scene.materials}
        faces_of = scene.material_faces

        def why(m: int) -> str:
            prims = (k for k, p in enumerate(scene.primitives) if p.material == m)
            return "; ".join(sorted({plan.primitives[k].reason for k in prims}))
    else:
        names = {i: material.name for i, material in enumerate(mesh.materials)}

        def faces_of(m: int) -> np.ndarray:
            return mesh.face_material == m

        def why(m: int) -> str:
            if chosen is not None and m not in chosen:
                return "its material is not among the materials asked for"
            return "its faces have no texture coordinates"

    return names, faces_of, why
