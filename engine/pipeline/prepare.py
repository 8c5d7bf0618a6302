"""A texture job's CPU preparation, apart from its model work: the materials check and the UVs (the
diffusion's layout and the output's), which is what takes a CPU host seconds to minutes (xatlas) while
the GPU would idle. :func:`prepare` makes a :class:`Prepared`; :func:`save_prepared` and
:func:`load_prepared` carry it between hosts as one ``.npz`` (arrays and a JSON header, no pickle, so a
tampered object store cannot run code on a GPU host); ``texture_mesh(..., prepared=...)`` takes it as is.

Cameras are not stored (they follow from the parameters in microseconds), nor the G-buffers: on a GPU
host they rasterize in milliseconds, and at 45 bytes a pixel they would cost more to ship than to make.
"""

from __future__ import annotations

import io
import json
import time
import zipfile
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from engine.errors import EngineError, MaterialSelectionError
from engine.geometry.raster import GLContext
from engine.geometry.scene_uv import PrimitiveUV, SceneUV, obj_material_uv, plan_scene_uv
from engine.geometry.uv import UVReport, decide_uv
from engine.io.mesh import material_choices, select_materials
from engine.meshdata import Mesh
from engine.params import TextureParams
from engine.pipeline.selection import MaterialSelection

PREP_FORMAT = 1
MAX_PREPARED_BYTES = 512 * 2**20  # a prepared file is read only up to this size (a 500k-face mesh: ~30 MB)


class PreparedMismatch(EngineError):
    """A prepared file that does not belong to this input, format or parameters."""

    def __init__(self, message: str) -> None:
        super().__init__(message, code="prepared_mismatch")


@dataclass(frozen=True)
class Prepared:
    """What preparation decided, for the model step to take as it is.

    uv_report: how the diffusion's UVs were made. unwrap: (vmapping (V',) int64, faces (F, 3) int64, uvs
    (V', 2) float64) of a fresh atlas, or None when the mesh's own UVs are kept. scene_uv: the output's
    UVs (a glTF scene or a multi-material OBJ), else None. chosen: the material indices a ``materials``
    selection textures (None: all). faces, vertices: the input's counts (checked when applied).
    key: what the parameters that shaped it were (:func:`prep_key`). seconds: wall time. selection:
    the :class:`MaterialSelection` made here, or None when read from a prepared file.
    """

    uv_report: UVReport
    unwrap: tuple[np.ndarray, np.ndarray, np.ndarray] | None
    scene_uv: SceneUV | None
    chosen: frozenset[int] | None
    faces: int
    vertices: int
    key: str
    seconds: float
    # the selection as made here, for a model step in the same process (not in the prepared file)
    selection: MaterialSelection | None = field(default=None, compare=False, repr=False)

    def target(self, mesh: Mesh) -> Mesh:
        """The mesh with the UVs the diffusion textures into. Raises :class:`PreparedMismatch` when
        ``mesh`` is not the mesh this was prepared from."""
        if (mesh.num_faces, len(mesh.vertices)) != (self.faces, self.vertices):
            raise PreparedMismatch(
                f"prepared for {self.faces} faces and {self.vertices} vertices, the mesh has "
                f"{mesh.num_faces} and {len(mesh.vertices)}"
            )
        if self.unwrap is None:
            return mesh
        vmapping, faces, uvs = self.unwrap
        n = len(vmapping)
        ok = (
            vmapping.ndim == 1
            and faces.shape == (self.faces, 3)
            and uvs.shape == (n, 2)
            and (n == 0 or (int(vmapping.min()) >= 0 and int(vmapping.max()) < self.vertices))
            and (faces.size == 0 or (int(faces.min()) >= 0 and int(faces.max()) < n))
            and bool(np.isfinite(uvs).all())
        )
        if not ok:
            raise PreparedMismatch("the prepared UV arrays do not fit the mesh (shapes or index ranges)")
        return mesh.with_uv(uvs, vmapping, faces)


def prep_key(params: TextureParams) -> str:
    """The parameters preparation depends on, as a string: a prepared file made under other ones is
    not used. (The unwrap budget is not among them: it decides how the UVs were made, not whether they
    fit.)"""
    materials = None if params.materials is None else list(params.materials)
    return json.dumps([params.uv, params.texture_size, materials], separators=(",", ":"), default=str)


def _check_materials(mesh: Mesh, params: TextureParams) -> MaterialSelection:
    if params.materials is None:
        return MaterialSelection.of(mesh, None)
    chosen = select_materials(material_choices(mesh), params.materials)
    selection = MaterialSelection.of(mesh, chosen)
    if not selection.faces.any():
        raise MaterialSelectionError(
            f"materials {list(params.materials)!r} select no face of the mesh",
            code="empty_selection",
            choices=material_choices(mesh),
        )
    per_slot = mesh.obj is not None and params.uv != "unwrap" and mesh.uv is not None
    partial = len(chosen) < len(material_choices(mesh))
    if mesh.scene is None and partial and not per_slot:
        raise MaterialSelectionError(
            "materials keeps the other parts of a mesh that is not a glTF scene only as an OBJ's "
            "slots in their own UVs: this one has no UVs, or uv=unwrap was asked for",
            code="materials_need_uvs",
            choices=material_choices(mesh),
        )
    return selection


def prepare(
    mesh: Mesh,
    params: TextureParams,
    *,
    glctx: GLContext,
    progress: Callable[[str, int, int], None] | None = None,
    should_cancel: Callable[[], bool] | None = None,
) -> Prepared:
    """Check the materials selection and make the UVs (stage 1 of
    :func:`engine.pipeline.texture.texture_mesh`).
    Raises :class:`MaterialSelectionError`, :class:`engine.errors.UVError`, or
    :class:`engine.errors.CanceledError` when ``should_cancel`` turns true (polled while xatlas runs)."""
    start = time.perf_counter()
    # the materials to texture (None: all); the others are kept, and shown to the model as they are
    selection = _check_materials(mesh, params)
    chosen = None if selection.chosen is None else set(selection.chosen)
    if progress is not None:
        progress("uv", 0, 1)
    # a glTF scene keeps its UVs in the output (each material baked in its primitives' own UVs); the
    # diffusion's latent texture needs one non-overlapping layout, so there "keep" means "auto"
    diffusion_uv = "auto" if mesh.scene is not None and params.uv == "keep" else params.uv
    atlas, uv_report = decide_uv(
        mesh,
        diffusion_uv,
        glctx,
        texture_size=params.texture_size,
        budget_s=params.uv_budget_s,
        should_cancel=should_cancel,
    )
    unwrap = None if atlas is None else (atlas.vmapping, atlas.faces, atlas.uvs)
    # and the output's UVs, decided per primitive (its own TEXCOORD set or the scene's shared atlas)
    scene_uv = None
    if mesh.scene is not None:
        scene_uv = plan_scene_uv(
            mesh,
            params.uv,
            glctx,
            texture_size=params.texture_size,
            budget_s=params.uv_budget_s,
            only=chosen,
            should_cancel=should_cancel,
        )
    elif mesh.obj is not None and params.uv != "unwrap" and len(mesh.materials) > 1 and mesh.uv is not None:
        scene_uv = obj_material_uv(mesh, chosen)  # an OBJ's slots keep their own UVs, one texture each
    return Prepared(
        uv_report,
        unwrap,
        scene_uv,
        None if chosen is None else frozenset(chosen),
        mesh.num_faces,
        len(mesh.vertices),
        prep_key(params),
        time.perf_counter() - start,
        selection,
    )


def save_prepared(prep: Prepared, path: Path) -> int:
    """Write ``prep`` to ``path`` (an .npz); returns its size in bytes."""
    arrays: dict[str, np.ndarray] = {}
    if prep.unwrap is not None:
        arrays["unwrap_vmapping"], arrays["unwrap_faces"], arrays["unwrap_uvs"] = prep.unwrap
    scene = None
    if prep.scene_uv is not None:
        s = prep.scene_uv
        arrays["scene_corner_uv"], arrays["scene_face_target"] = s.corner_uv, s.face_target
        prims = []
        for k, p in enumerate(s.primitives):
            for name in ("vertex_map", "faces", "uv"):
                value = getattr(p, name)
                if value is not None:
                    arrays[f"prim{k}_{name}"] = value
            prims.append({"mode": p.mode, "reason": p.reason, "texcoord": p.texcoord})
        scene = {"primitives": prims, "atlas": None if s.atlas is None else asdict(s.atlas)}
    header = {
        "format": PREP_FORMAT,
        "uv_report": asdict(prep.uv_report),
        "scene_uv": scene,
        "chosen": None if prep.chosen is None else sorted(prep.chosen),
        "faces": prep.faces,
        "vertices": prep.vertices,
        "key": prep.key,
        "seconds": prep.seconds,
    }
    arrays["header"] = np.frombuffer(json.dumps(header).encode(), np.uint8)
    path = Path(path)
    with path.open("wb") as fh:
        np.savez(fh, **arrays)
    return path.stat().st_size


def load_prepared(path: Path, params: TextureParams | None = None) -> Prepared:
    """Read a prepared file (never unpickles). Raises :class:`PreparedMismatch` for another format, a
    file over :data:`MAX_PREPARED_BYTES`, or one prepared under other parameters than ``params``."""
    path = Path(path)
    if path.stat().st_size > MAX_PREPARED_BYTES:
        raise PreparedMismatch(f"the prepared file is {path.stat().st_size} bytes, over {MAX_PREPARED_BYTES}")
    raw = path.read_bytes()
    try:
        # np.savez stores its members uncompressed: anything else (a deflated member that would inflate
        # past the cap) is not ours, and is refused before a byte of it is inflated
        with zipfile.ZipFile(io.BytesIO(raw)) as zf:
            members = zf.infolist()
        if any(m.compress_type != zipfile.ZIP_STORED for m in members) or (
            sum(m.file_size for m in members) > MAX_PREPARED_BYTES
        ):
            raise PreparedMismatch("the prepared file has compressed or oversized members")
        with np.load(io.BytesIO(raw), allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
        header = json.loads(bytes(data.pop("header")).decode())
        return _from_arrays(header, data, params)
    except PreparedMismatch:
        raise
    except (ValueError, KeyError, TypeError, OSError, zipfile.BadZipFile, json.JSONDecodeError) as exc:
        raise PreparedMismatch(f"the prepared file does not read: {exc}") from exc


def _from_arrays(header: dict, data: dict, params: TextureParams | None) -> Prepared:
    if header.get("format") != PREP_FORMAT:
        raise PreparedMismatch(
            f"prepared file format {header.get('format')!r}, this engine reads {PREP_FORMAT}"
        )
    if params is not None and header["key"] != prep_key(params):
        raise PreparedMismatch("the prepared file was made for other UV or material parameters")
    unwrap = None
    if "unwrap_vmapping" in data:
        unwrap = (data["unwrap_vmapping"], data["unwrap_faces"], data["unwrap_uvs"])
    scene_uv = None
    if header["scene_uv"] is not None:
        s = header["scene_uv"]
        prims = tuple(
            PrimitiveUV(
                p["mode"],
                p["reason"],
                p["texcoord"],
                data.get(f"prim{k}_vertex_map"),
                data.get(f"prim{k}_faces"),
                data.get(f"prim{k}_uv"),
            )
            for k, p in enumerate(s["primitives"])
        )
        atlas = None if s["atlas"] is None else UVReport(**s["atlas"])
        scene_uv = SceneUV(prims, atlas, data["scene_corner_uv"], data["scene_face_target"])
    return Prepared(
        UVReport(**header["uv_report"]),
        unwrap,
        scene_uv,
        None if header["chosen"] is None else frozenset(header["chosen"]),
        int(header["faces"]),
        int(header["vertices"]),
        header["key"],
        float(header["seconds"]),
    )
