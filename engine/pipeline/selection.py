"""A ``materials`` selection, one value for the whole job: the chosen materials, the faces they cover,
and the known pixels of the parts that keep their own textures."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from engine.backends.base import DiffusionBackend
from engine.chunks import Chunker, MemoryBudget
from engine.geometry.cameras import Camera
from engine.geometry.raster import GLContext, rasterize
from engine.geometry.render import material_colors
from engine.meshdata import Mesh
from engine.params import (
    TextureParams,
)
from engine.pipeline.diffusion import KnownPixels
from engine.pipeline.fill_plan import (
    soft_mask,
)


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


def kept_pixels(
    backend: DiffusionBackend,
    glctx: GLContext,
    mesh: Mesh,
    selection: MaterialSelection,
    cameras: list[Camera],
    params: TextureParams,
    memory: MemoryBudget | None,
    latent_res: int,
) -> KnownPixels:
    """The main views' known pixels for a ``materials`` selection: its kept faces with
    their own materials (the input's textures and factors, in its own UVs), encoded, with a mask
    softened by a Gaussian of one latent pixel; every look takes them to each step with its own views'
    starting noise (:class:`KnownPixels`)."""
    device = backend.device
    res, scale = params.resolution, backend.vae_scale_factor
    n = len(cameras)
    buf = rasterize(
        glctx, mesh.normalized_vertices(), mesh.faces, cameras, res, uv=mesh.uv, face_mask=mesh.valid_faces()
    )
    colors = material_colors(mesh, buf)
    kept_t = torch.from_numpy(selection.kept)
    hard_all = buf.mask & kept_t[buf.face_id.clamp_min(0)]
    soft = torch.zeros(n, 1, res, res)

    def encode(s: slice) -> torch.Tensor:
        on, hard = buf.mask[s].to(device), hard_all[s].to(device)
        soft[s] = soft_mask(hard, radius=float(max(1, scale)), within=on).cpu()
        images = torch.where(hard[:, None], colors[s].to(device), 0.5)
        return backend.encode(images).float()

    encoder = Chunker(n, params.view_chunk, device, budget=memory, stage="known_encode")
    with torch.no_grad():
        latents = encoder.map(encode)
    lat_mask = F.avg_pool2d(soft, scale) if scale > 1 else soft
    return KnownPixels(latents, lat_mask.to(device))  # each look's noise: its views' own
