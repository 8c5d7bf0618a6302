"""The OBJ and MTL of a mesh that did not come from an OBJ (a glTF scene, PLY, STL, OFF), flattened: one
object named after the input, one ``usemtl`` a material slot under its own name, the generated texture
on the slots the job textured and, for a ``materials`` selection, the other slots with their own
images at their own UVs, as they came in."""

from __future__ import annotations

import numpy as np

from engine.io.result import slot_of_faces
from engine.meshdata import Mesh


def flat_obj(
    mesh: Mesh, stem: str, name: str, *, keep: frozenset[int] = frozenset(), source: Mesh | None = None
) -> str:
    """``stem``.obj's text: ``mesh``'s vertices and UVs, its faces grouped by slot in face order; the
    faces of the ``keep`` slots take ``source``'s UVs (the mesh as loaded: face i is ``mesh``'s face i)."""
    lines = [f"mtllib {stem}.mtl", f"o {name}"]
    lines += [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in mesh.vertices]
    lines += [f"vt {u:.9g} {v:.9g}" for u, v in mesh.uv]
    own_uv = kept_uv(keep, source)
    if own_uv is not None:
        lines += [f"vt {u:.9g} {v:.9g}" for u, v in own_uv]
    slots = slot_of_faces(mesh)
    current = None
    for i in range(mesh.num_faces):
        slot = int(slots[i])
        if slot != current:
            lines.append(f"usemtl {slot_name(mesh, slot)}")
            current = slot
        a, b, c = (mesh.faces[i] + 1).tolist()
        if own_uv is not None and slot in keep:
            ta, tb, tc = (source.faces[i] + 1 + len(mesh.uv)).tolist()
            lines.append(f"f {a}/{ta} {b}/{tb} {c}/{tc}")
        else:
            lines.append(f"f {a}/{a} {b}/{b} {c}/{c}")
    return "\n".join(lines) + "\n"


def flat_mtl(
    mesh: Mesh, maps: dict[str, str], *, kept: dict[int, str | None] | None = None
) -> tuple[str, dict]:
    """``stem``.mtl's text for one look and the {file name: image} of the kept slots' own images: every
    used slot a ``newmtl`` under its name; a textured slot names the look's files (``maps``: {map
    statement: file name}), a kept slot (``kept``: {slot: its own image's file name, or None}) its own
    image, or only its colour when it has none."""
    kept = kept or {}
    blocks, images = [], {}
    for slot in sorted(set(slot_of_faces(mesh).tolist())):
        material = mesh.materials[slot] if mesh.materials else None
        r, g, b = material.base_color[:3] if material is not None and slot in kept else (1.0, 1.0, 1.0)
        block = [f"newmtl {slot_name(mesh, slot)}", "Ka 1 1 1", f"Kd {r:.6g} {g:.6g} {b:.6g}", "Ks 0 0 0"]
        block += ["d 1", "illum 1"]
        if slot not in kept:
            block += [f"{statement} {file}" for statement, file in maps.items()]
        elif kept[slot] is not None and material is not None and material.image is not None:
            images[kept[slot]] = material.image
            block.append(f"map_Kd {kept[slot]}")
        blocks.append("\n".join(block))
    return "\n\n".join(blocks) + "\n", images


def kept_uv(keep: frozenset[int], source: Mesh | None) -> np.ndarray | None:
    """``source``'s UVs for the kept slots' faces (NaN as 0), or None when nothing is kept."""
    if not keep or source is None or source.uv is None:
        return None
    return np.nan_to_num(source.uv, nan=0.0)


def slot_name(mesh: Mesh, slot: int) -> str:
    """A slot's name as the OBJ and MTL write it (no spaces: they end a name there)."""
    name = mesh.materials[slot].name if mesh.materials else f"material_{slot}"
    return "_".join(name.split()) or f"material_{slot}"
