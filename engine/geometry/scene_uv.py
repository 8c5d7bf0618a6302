"""The output UVs of a glTF scene, decided per primitive: ``keep`` bakes into the primitive's own
TEXCOORD set (one texture per material), ``unwrap`` packs primitives into one shared atlas written as a
new TEXCOORD set, ``auto`` keeps usable UVs (texels reused within a primitive, as mirrored halves, are the
artist's choice and stay shared) and unwraps the rest (no UVs, non-finite UVs, UVs that cover no area).

The atlas is unwrapped once per primitive (in the world space of its first placement, so texel density
follows world size), so a mesh used by several nodes keeps one layout that all its instances share.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from engine.errors import CanceledError
from engine.geometry.raster import GLContext
from engine.geometry.uv import MAX_AUTO_OVERLAP, UNWRAP_BUDGET_S, UVReport, uv_quality
from engine.geometry.uv import unwrap as make_atlas
from engine.meshdata import Mesh
from engine.params import UV_MODES

ATLAS = -1  # face_target of a face baked into the shared atlas
UNTEXTURED = -2  # face_target of a face left as it was


@dataclass(frozen=True)
class PrimitiveUV:
    """What the output does with one primitive's UVs.

    mode: "keep" (its own TEXCOORD set), "unwrap" (the shared atlas) or "none" (left as it was).
    reason: why. texcoord: the TEXCOORD set the output's base colour reads (None for "none"; for
    "unwrap" the new set, the first index the primitive does not use yet). For "unwrap":
    vertex_map (V',) int64, each new vertex's source vertex in the primitive's accessors; faces (F, 3)
    int64 new triangles in the primitive's own order and winding; uv (V', 2) float64 atlas UVs (v up).
    """

    mode: str
    reason: str
    texcoord: int | None
    vertex_map: np.ndarray | None = None
    faces: np.ndarray | None = None
    uv: np.ndarray | None = None


@dataclass(frozen=True)
class SceneUV:
    """The output UVs of a whole scene.

    primitives: one :class:`PrimitiveUV` per :attr:`SceneMap.primitives`. atlas: the xatlas report of
    the shared atlas (None when nothing was unwrapped). corner_uv: (F, 3, 2) float32 UVs of each
    flattened face's corners in its output layout (zeros for untextured faces). face_target: (F,)
    int64, the glTF material whose own texture a kept face is baked into, :data:`ATLAS` or
    :data:`UNTEXTURED`.
    """

    primitives: tuple[PrimitiveUV, ...]
    atlas: UVReport | None
    corner_uv: np.ndarray
    face_target: np.ndarray

    def report(self, scene) -> list[dict]:
        """One entry per primitive for the metrics: where it is, what was done and why."""
        out = []
        for k, (prim, plan) in enumerate(zip(scene.primitives, self.primitives)):
            out.append(
                {
                    "mesh": prim.mesh,
                    "primitive": prim.index,
                    "material": prim.material,
                    "faces": prim.faces,
                    "instances": len(scene.instances_of(k)),
                    "uv": plan.mode,
                    "texcoord": plan.texcoord,
                    "reason": plan.reason,
                }
            )
        return out


def _decide(mesh: Mesh, k: int, mode: str, glctx: GLContext) -> tuple[str, str]:
    scene = mesh.scene
    prim = scene.primitives[k]
    if prim.material is None:
        if mode == "keep":
            return "none", "it has no material (uv=auto or unwrap gives it one)"
        return "unwrap", "it has no material"
    if mode == "unwrap":
        return "unwrap", "asked for"
    if prim.texcoord is None:
        if mode == "keep":
            return "none", "it has no TEXCOORD set for its base colour (uv=auto unwraps it)"
        return "unwrap", "it has no TEXCOORD set for its base colour"
    if mode == "keep":
        return "keep", "asked for"
    inst = scene.first_instance(k)
    uv = mesh.uv[inst.vertex_start : inst.vertex_start + inst.vertex_count]
    faces = mesh.faces[inst.face_start : inst.face_start + inst.face_count] - inst.vertex_start
    if not np.isfinite(uv).all():
        return "unwrap", f"TEXCOORD_{prim.texcoord} holds non-finite values"
    util, overlap = uv_quality(glctx, uv, faces)
    if util == 0.0:
        return "unwrap", f"TEXCOORD_{prim.texcoord} covers no area"
    # overlap within a primitive is reuse the artist chose (mirrored halves, repeated parts): kept, and
    # those texels get one colour; uv=unwrap gives every face its own texels instead
    shared = f", {overlap:.0%} of its texels reused" if overlap > MAX_AUTO_OVERLAP else ""
    return "keep", f"usable TEXCOORD_{prim.texcoord}{shared}"


def plan_scene_uv(
    mesh: Mesh,
    mode: str,
    glctx: GLContext,
    *,
    texture_size: int = 1024,
    budget_s: float = UNWRAP_BUDGET_S,
    only: set[int] | None = None,
    should_cancel: Callable[[], bool] | None = None,
) -> SceneUV:
    """Decide and build the output UVs of ``mesh`` (a flattened glTF scene, ``mesh.scene`` set).

    An unwrapped primitive's atlas UVs become its next TEXCOORD set; the atlas is xatlas's when it
    finishes within ``budget_s``, else a projection atlas (:func:`engine.geometry.uv.unwrap`). With ``only``
    (glTF material indices) every primitive of another material is left as it was ("none").
    """
    if mode not in UV_MODES:
        raise ValueError(f"uv mode must be one of {UV_MODES}, got {mode!r}")
    scene = mesh.scene
    if scene is None:
        raise ValueError("mesh must be a glTF scene (mesh.scene is None)")
    decisions = []
    for k, prim in enumerate(scene.primitives):  # one UV raster a primitive: each polls cancel
        if should_cancel is not None and should_cancel():
            raise CanceledError("canceled while deciding the scene's UVs")
        if only is not None and prim.material not in only:
            decisions.append(("none", "its material is not among the materials asked for"))
        elif scene.first_instance(k) is None:
            decisions.append(("none", "no node uses it"))
        else:
            decisions.append(_decide(mesh, k, mode, glctx))
    unwrap = [k for k, (m, _) in enumerate(decisions) if m == "unwrap"]

    atlas_report, atlas = None, {}
    if unwrap:
        start = time.perf_counter()
        verts, faces, spans, offset = [], [], [], 0
        for k in unwrap:
            inst = scene.first_instance(k)
            verts.append(mesh.vertices[inst.vertex_start : inst.vertex_start + inst.vertex_count])
            f = mesh.faces[inst.face_start : inst.face_start + inst.face_count] - inst.vertex_start
            if inst.flipped:  # back to the primitive's own winding
                f = f[:, [0, 2, 1]]
            faces.append(f + offset)
            spans.append((offset, len(f)))
            offset += inst.vertex_count
        v, f = np.concatenate(verts), np.concatenate(faces)
        center = 0.5 * (v.min(0) + v.max(0))
        scale = 1.0 / max(float(np.linalg.norm(v - center, axis=1).max()), 1e-12)
        made = make_atlas(
            (v - center) * scale, f, resolution=texture_size, budget_s=budget_s, should_cancel=should_cancel
        )
        vmapping, new_faces, uvs = made.vmapping, made.faces, made.uvs
        row = 0
        for k, (v0, count) in zip(unwrap, spans):
            tri = new_faces[row : row + count]
            row += count
            used, local = np.unique(tri, return_inverse=True)
            atlas[k] = (vmapping[used] - v0, local.reshape(-1, 3), uvs[used])
        util, overlap = uv_quality(glctx, uvs, new_faces)
        atlas_report = UVReport(
            "unwrap",
            util,
            overlap,
            time.perf_counter() - start,
            attempts=made.attempts,
            reason="scene atlas",
            method=made.method,
            charts=made.charts,
            fallback=made.fallback,
            estimate=None if made.estimate is None else made.estimate.as_dict(),
        )

    corner = np.zeros((mesh.num_faces, 3, 2), np.float32)
    target = np.full(mesh.num_faces, UNTEXTURED, dtype=np.int64)
    if mesh.uv is not None:
        own = np.nan_to_num(mesh.uv[mesh.faces], nan=0.0)
    plans = []
    for k, (m, reason) in enumerate(decisions):
        prim = scene.primitives[k]
        if m == "unwrap":
            vmap, tri, uv = atlas[k]
            plans.append(PrimitiveUV("unwrap", reason, prim.texcoord_sets, vmap, tri, uv))
        else:
            plans.append(PrimitiveUV(m, reason, prim.texcoord if m == "keep" else None))
        for inst in scene.instances_of(k):
            rows = slice(inst.face_start, inst.face_start + inst.face_count)
            if m == "unwrap":
                c = atlas[k][2][atlas[k][1]]
                corner[rows] = c[:, [0, 2, 1]] if inst.flipped else c
                target[rows] = ATLAS
            elif m == "keep":
                corner[rows] = own[rows]
                target[rows] = prim.material
    return SceneUV(tuple(plans), atlas_report, corner, target)


def obj_material_uv(mesh: Mesh, only: set[int] | None = None) -> SceneUV:
    """The output UVs of a multi-material OBJ: each slot bakes its own texture in the file's own UVs
    (faces without UVs, and with ``only`` the slots not in it, stay untextured)."""
    uv = np.nan_to_num(mesh.uv, nan=0.0)[mesh.faces].astype(np.float32)
    has = np.isfinite(mesh.uv[mesh.faces]).all(axis=(1, 2))
    if only is not None:
        has &= np.isin(mesh.face_material, sorted(only))
    target = np.where(has, mesh.face_material, UNTEXTURED).astype(np.int64)
    return SceneUV((), None, uv, target)
