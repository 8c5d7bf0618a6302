"""OBJ in and out with its structure kept: the faces in file order with their ``o`` object, ``g`` group
and ``usemtl`` material, and the MTL's blocks, so that the OBJ zip that comes back has the input's
names, groups and material slots, and each material keeps its other maps and values.

Materials' base colours (``Kd`` times ``map_Kd``) are read through trimesh's MTL parser.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

import numpy as np

from engine.errors import MeshError

# MTL statements whose last argument names a file (the other maps travel with the output)
MAP_KEYS = ("map_ka", "map_kd", "map_ks", "map_ns", "map_d", "map_bump", "bump", "disp", "decal", "norm")
MAP_KEYS += ("map_pr", "map_pm", "map_ps", "map_ke", "refl")


@dataclass(frozen=True)
class ObjLayout:
    """The structure of an OBJ file, by flattened face (the file's order, polygons fanned).

    objects, groups: the ``o`` and ``g`` names in order of first use ("" before any). face_object,
    face_group: (F,) int64 indices into them. mtl: {material name: the MTL block's lines after
    ``newmtl``}. files: {relative name: bytes} of the maps those blocks name besides ``map_Kd``.
    """

    objects: tuple[str, ...]
    groups: tuple[str, ...]
    face_object: np.ndarray
    face_group: np.ndarray
    mtl: dict = field(default_factory=dict)
    files: dict = field(default_factory=dict, repr=False)


def _index(token: str, count: int, what: str) -> int:
    i = int(token)
    i = i - 1 if i > 0 else count + i
    if not 0 <= i < count:
        raise MeshError(f"a face refers to {what} {token}, which the file does not have", code="parse_error")
    return i


def parse_mtl_blocks(text: str) -> dict[str, list[str]]:
    """{material name: its lines (stripped, without ``newmtl``)} of an MTL file."""
    blocks: dict[str, list[str]] = {}
    current: list[str] | None = None
    for line in text.splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        if line.split()[0].lower() == "newmtl":
            current = blocks.setdefault(line[6:].strip(), [])
        elif current is not None:
            current.append(line)
    return blocks


def map_file(line: str) -> str | None:
    """The file a map statement names (its last argument), or None for other statements."""
    parts = line.split()
    return parts[-1] if len(parts) > 1 and parts[0].lower() in MAP_KEYS else None


def load_obj(path: Path, resolver, name: str):
    """Read an OBJ (with its MTL and images through ``resolver``) into a Mesh with ``obj`` layout."""
    import trimesh.exchange.obj as tobj

    from engine.mesh import Material, Mesh, _material_of

    text = path.read_bytes().decode("utf-8", errors="replace")
    pos: list[list[float]] = []
    tex: list[list[float]] = []
    corners: list[tuple[int, int]] = []
    face_obj: list[int] = []
    face_grp: list[int] = []
    face_mat: list[int] = []
    objects: dict[str, int] = {}
    groups: dict[str, int] = {}
    slots: dict[str, int] = {}
    mtllibs: list[str] = []
    obj, grp, mat = -1, -1, -1
    for lineno, raw in enumerate(text.splitlines(), 1):
        parts = raw.split()
        if not parts:
            continue
        key = parts[0]
        try:
            if key == "v":
                pos.append([float(parts[1]), float(parts[2]), float(parts[3])])
            elif key == "vt":
                tex.append([float(parts[1]), float(parts[2]) if len(parts) > 2 else 0.0])
            elif key == "f":
                refs = [p.split("/") for p in parts[1:]]
                if len(refs) < 3:
                    continue
                ids = [
                    (
                        _index(r[0], len(pos), "vertex"),
                        _index(r[1], len(tex), "texture vertex") if len(r) > 1 and r[1] else -1,
                    )
                    for r in refs
                ]
                if obj < 0:
                    obj = objects.setdefault("", len(objects))
                if grp < 0:
                    grp = groups.setdefault("", len(groups))
                if mat < 0:
                    mat = slots.setdefault("", len(slots))
                for i in range(1, len(ids) - 1):  # polygons are fanned, as every OBJ reader does
                    corners += [ids[0], ids[i], ids[i + 1]]
                    face_obj.append(obj)
                    face_grp.append(grp)
                    face_mat.append(mat)
            elif key == "o":
                obj = objects.setdefault(raw.strip()[1:].strip(), len(objects))
            elif key == "g":
                grp = groups.setdefault(raw.strip()[1:].strip(), len(groups))
            elif key == "usemtl":
                mat = slots.setdefault(raw.strip()[6:].strip(), len(slots))
            elif key == "mtllib":
                mtllibs.append(raw.strip()[6:].strip())
        except (ValueError, IndexError) as exc:
            raise MeshError(
                f"line {lineno} of the OBJ cannot be read: {raw.strip()[:80]!r}", code="parse_error"
            ) from exc
    if not corners:
        raise MeshError("the file has no triangle faces (a point cloud or lines?)", code="no_faces")

    pairs = np.asarray(corners, dtype=np.int64)
    unique, inverse = np.unique(pairs, axis=0, return_inverse=True)
    vertices = np.asarray(pos, dtype=np.float64)[unique[:, 0]]
    uv = None
    if tex and (unique[:, 1] >= 0).any():
        t = np.asarray(tex, dtype=np.float64)
        uv = np.where((unique[:, 1] >= 0)[:, None], t[np.maximum(unique[:, 1], 0)], np.nan)

    blocks: dict[str, list[str]] = {}
    files: dict[str, bytes] = {}
    parsed: dict = {}
    for lib in mtllibs:
        try:
            data = resolver.get(lib)
        except Exception:  # a missing MTL leaves the default material, as other readers do
            continue
        mtl_text = data.decode("utf-8", errors="replace")
        blocks.update(parse_mtl_blocks(mtl_text))
        parsed.update(tobj.parse_mtl(mtl_text, resolver=resolver))
    for lines in blocks.values():
        for line in lines:
            ref = map_file(line)
            if ref and line.split()[0].lower() != "map_kd" and ref not in files:
                if re.search(r"(^|/)\.\.(/|$)", ref) or PurePosixPath(ref).is_absolute():
                    continue
                try:
                    files[ref] = resolver.get(ref)
                except Exception:
                    continue

    import trimesh

    materials = []
    for slot_name in slots:
        kwargs = dict(parsed.get(slot_name, {}))
        if not kwargs:
            materials.append(Material(name=slot_name or "default"))
            continue
        kwargs.pop("name", None)
        simple = trimesh.visual.material.SimpleMaterial(name=slot_name, **kwargs)
        materials.append(_material_of(trimesh.visual.TextureVisuals(material=simple), slot_name))
    layout = ObjLayout(
        tuple(objects),
        tuple(groups),
        np.asarray(face_obj, dtype=np.int64),
        np.asarray(face_grp, dtype=np.int64),
        blocks,
        files,
    )
    return Mesh(
        vertices=vertices,
        faces=inverse.reshape(-1, 3).astype(np.int64),
        uv=uv,
        face_material=np.asarray(face_mat, dtype=np.int64),
        materials=tuple(materials),
        source_format="obj",
        name=name,
        obj=layout,
    )


def obj_text(mesh, layout: ObjLayout, *, mtllib: str) -> str:
    """The OBJ of ``mesh`` (its vertices and UVs, v up) with ``layout``'s objects, groups and the
    mesh's material slots emitted where they change along the face order."""
    lines = ["# meshtex", f"mtllib {mtllib}"]
    lines += [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in mesh.vertices]
    uv = np.nan_to_num(mesh.uv, nan=0.0)
    lines += [f"vt {u:.9g} {v:.9g}" for u, v in uv]
    obj = grp = mat = -1
    names = [m.name for m in mesh.materials]
    for i, (a, b, c) in enumerate(mesh.faces + 1):
        if layout.face_object[i] != obj:
            obj = layout.face_object[i]
            if layout.objects[obj]:
                lines.append(f"o {layout.objects[obj]}")
        if layout.face_group[i] != grp:
            grp = layout.face_group[i]
            if layout.groups[grp]:
                lines.append(f"g {layout.groups[grp]}")
        if mesh.face_material[i] != mat:
            mat = mesh.face_material[i]
            lines.append(f"usemtl {names[mat]}")
        lines.append(f"f {a}/{a} {b}/{b} {c}/{c}")
    return "\n".join(lines) + "\n"


def mtl_text(mesh, layout: ObjLayout, textures: dict[int, str]) -> str:
    """The MTL: each slot's input block with its other maps and values, ``Kd`` white and ``map_Kd``
    naming its generated texture (``textures``: {slot: file name}; slots without one keep theirs)."""
    out = ["# meshtex"]
    for slot, material in enumerate(mesh.materials):
        block = layout.mtl.get(material.name, [])
        out.append(f"newmtl {material.name}")
        if slot in textures:
            out += [ln for ln in block if ln.split()[0].lower() not in ("kd", "map_kd")]
            out += ["Kd 1 1 1", f"map_Kd {textures[slot]}"]
        else:
            out += block or ["Kd 1 1 1"]
        out.append("")
    return "\n".join(out)
