"""OBJ in and out with its structure kept: the faces in file order with their ``o`` object, ``g`` group
and ``usemtl`` material, and the MTL's blocks, so that the OBJ zip that comes back has the input's
names, groups and material slots, and each material keeps its other maps and values.

Materials' base colours (``Kd`` times ``map_Kd``) are read through trimesh's MTL parser.
"""

from __future__ import annotations

import contextlib
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

import numpy as np

from engine.errors import MeshError


def too_many_materials(count: int, cap: int) -> MeshError:
    """The refusal of a file with more materials than the cap."""
    return MeshError(
        f"the file has {count} materials, more than the {cap} allowed (MESHTEX_MAX_MATERIALS): each is "
        "baked into a texture of its own; merge materials that share a look",
        code="too_many_materials",
    )


def check_pixels(size: tuple[int, int], cap: int, what: str) -> None:
    """Refuse an image whose decoded size passes the pixel cap (``image_too_large``), before decoding."""
    width, height = size
    if width * height > cap:
        raise MeshError(
            f"{what} is {width} x {height} pixels; the limit is {cap} pixels (MESHTEX_MAX_IMAGE_PIXELS)",
            code="image_too_large",
        )


class DecodedImages:
    """A mesh's decoded textures: each source (a key naming the bytes: their hash, or a resolved
    path) decoded once however many materials name it, and all of them under a total pixel cap."""

    def __init__(self, per_image: int, total: int) -> None:
        self.per_image, self.total = per_image, total
        self.pixels = 0
        self._cache: dict = {}

    def decode(
        self,
        key,
        size: tuple[int, int],
        what: str,
        decode: Callable[[], np.ndarray],
        data: bytes | None = None,
    ) -> np.ndarray:
        """The cached image of ``key``, or ``decode()`` once its ``size`` passed both caps (and, given
        its bytes ``data``, a JPEG's scan count: each scan is a pass over every pixel)."""
        if key in self._cache:
            return self._cache[key]
        check_pixels(size, self.per_image, what)
        if data is not None and data[:2] == b"\xff\xd8":
            from engine.io.mask import MAX_JPEG_SCANS, jpeg_scans

            try:
                scans = jpeg_scans(data)
            except (ValueError, IndexError):
                scans = 0  # let the decoder say what is wrong with it
            if scans > MAX_JPEG_SCANS:
                raise MeshError(
                    f"{what} is a JPEG of {scans} scans; at most {MAX_JPEG_SCANS} are read",
                    code="image_too_large",
                )
        if self.pixels + size[0] * size[1] > self.total:
            raise MeshError(
                f"the textures decode to more than {self.total} pixels together (at {what}); "
                "(MESHTEX_MAX_TOTAL_IMAGE_PIXELS)",
                code="image_too_large",
            )
        self.pixels += size[0] * size[1]
        self._cache[key] = image = decode()
        return image


class _ReadOnce:
    """A resolver that reads each name once (trimesh asks again for every material naming a file)."""

    def __init__(self, resolver) -> None:
        self.resolver, self.read = resolver, {}

    def get(self, name: str) -> bytes:
        if name not in self.read:
            self.read[name] = self.resolver.get(name)
        return self.read[name]

    def __getattr__(self, attr):
        return getattr(self.resolver, attr)


# MTL statements whose last argument names a file (the other maps travel with the output)
MAP_KEYS = ("map_ka", "map_kd", "map_ks", "map_ns", "map_d", "map_bump", "bump", "disp", "decal", "norm")
MAP_KEYS += ("map_pr", "map_pm", "map_ps", "map_ke", "refl")


@dataclass(frozen=True)
class ObjLayout:
    """The structure of an OBJ file, by flattened face (the file's order, polygons fanned).

    objects, groups: the ``o`` and ``g`` names in order of first use ("" before any). face_object,
    face_group: (F,) int64 indices into them. mtl: {material name: the MTL block's lines after
    ``newmtl``}. files: {relative name: bytes} of the maps those blocks name besides ``map_Kd``.
    kd_files: the same for their ``map_Kd`` files (read only when textures are; a ``materials``
    selection's other slots keep them).
    """

    objects: tuple[str, ...]
    groups: tuple[str, ...]
    face_object: np.ndarray
    face_group: np.ndarray
    mtl: dict = field(default_factory=dict)
    files: dict = field(default_factory=dict, repr=False)
    notes: tuple[str, ...] = ()  # what the reader tolerated (the manifest lists them)
    kd_files: dict = field(default_factory=dict, repr=False)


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


def _is_map_kd(line: str) -> bool:
    return line.split(maxsplit=1)[0].lower() == "map_kd" if line.strip() else False


def map_file(line: str) -> str | None:
    """The file a map statement names (its last argument), or None for other statements."""
    parts = line.split()
    return parts[-1] if len(parts) > 1 and parts[0].lower() in MAP_KEYS else None


@dataclass(frozen=True)
class _Parsed:
    positions: np.ndarray  # (P, 3) float64
    texcoords: np.ndarray  # (T, 2) float64
    corners: np.ndarray  # (3F, 2) int64: (position, texcoord or -1) of each triangle corner
    face_object: np.ndarray  # (F,) int64, and the same for groups and material slots
    face_group: np.ndarray
    face_slot: np.ndarray
    objects: list[str]
    groups: list[str]
    slots: list[str]
    mtllibs: list[str]


def parse_obj_plain(text: str) -> _Parsed:
    """The reference reader: line by line, any polygon (fanned), relative (negative) indices."""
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
                        _index(r[1], len(tex), "texture vertex") if len(r) > 1 and r[1] and tex else -1,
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
            line = raw.strip()[:80]
            raise MeshError(f"line {lineno} of the OBJ cannot be read: {line!r}", code="parse_error") from exc
    return _Parsed(
        np.asarray(pos, dtype=np.float64).reshape(-1, 3),
        np.asarray(tex, dtype=np.float64).reshape(-1, 2),
        np.asarray(corners, dtype=np.int64).reshape(-1, 2),
        np.asarray(face_obj, dtype=np.int64),
        np.asarray(face_grp, dtype=np.int64),
        np.asarray(face_mat, dtype=np.int64),
        list(objects),
        list(groups),
        list(slots),
        mtllibs,
    )


def _numbers(lines: list[str], width: int, skip: int) -> np.ndarray | None:
    """(len(lines), width) floats of statements that hold exactly ``width`` numbers after ``skip``
    characters, or None when some line holds another count."""
    try:
        flat = np.array(" ".join(line[skip:] for line in lines).split(), dtype=np.float64)
    except ValueError:
        return None
    return flat.reshape(-1, width) if flat.size == width * len(lines) else None


def parse_obj(text: str) -> _Parsed:
    """Read an OBJ: whole statements at once with numpy when every face is a triangle written in one
    form with absolute indices (what exporters write); :func:`parse_obj_plain` otherwise."""
    v_lines: list[str] = []
    vt_lines: list[str] = []
    f_lines: list[str] = []
    events: list[tuple[int, str, str]] = []  # (faces before it, statement, name)
    mtllibs: list[str] = []
    for raw in text.splitlines():
        line = raw.strip()
        if line.startswith("v "):
            v_lines.append(line)
        elif line.startswith("vt "):
            vt_lines.append(line)
        elif line.startswith("f "):
            f_lines.append(line)
        elif line.startswith(("o ", "g ", "usemtl ")) or line in ("o", "g"):
            key, _, name = line.partition(" ")
            events.append((len(f_lines), key, name.strip()))
        elif line.startswith("mtllib "):
            mtllibs.append(line[6:].strip())
        elif not line or line.startswith(("#", "vn ", "s ", "vp ", "l ", "p ")):
            continue
        elif line.split(maxsplit=1)[0] in ("v", "vt", "f", "o", "g", "usemtl", "mtllib"):
            return parse_obj_plain(text)  # tabs or other spacing
    if not f_lines:
        return parse_obj_plain(text)
    first = f_lines[0].split()[1]
    form = first.count("/") + (0 if "//" not in first else -1)  # 0: v, 1: v/vt, 2: v/vt/vn, -1: v//vn
    slashes = 3 * first.count("/")
    if any(line.count("/") != slashes for line in f_lines):
        return parse_obj_plain(text)  # faces written in several forms, or polygons
    body = " ".join(line[2:] for line in f_lines)
    if len(body.split()) != 3 * len(f_lines):
        return parse_obj_plain(text)  # polygons
    if form == -1:
        body = body.replace("//", " ")
    else:
        body = body.replace("/", " ")
    per = {0: 1, 1: 2, 2: 3, -1: 2}[form]
    try:
        ids = np.array(body.split(), dtype=np.int64)
    except ValueError:
        return parse_obj_plain(text)
    if ids.size != len(f_lines) * 3 * per or (ids <= 0).any():
        return parse_obj_plain(text)  # polygons, mixed forms or relative indices
    ids = ids.reshape(-1, 3, per) - 1
    pos = _numbers(v_lines, 3, 2)
    if pos is None:  # colours after the position, or a malformed line (which the reference names)
        try:
            pos = np.array([line.split()[1:4] for line in v_lines], dtype=np.float64)
        except ValueError:
            return parse_obj_plain(text)
        if pos.ndim != 2 or pos.shape[1] != 3:  # a line with fewer than three coordinates
            return parse_obj_plain(text)
    tex = _numbers(vt_lines, 2, 3)
    if tex is None:
        try:
            tex = np.array([(line.split()[1:3] + ["0"])[:2] for line in vt_lines], dtype=np.float64).reshape(
                -1, 2
            )
        except ValueError:
            return parse_obj_plain(text)
    vt = ids[..., 1] if form in (1, 2) else np.full(ids.shape[:2], -1, np.int64)
    if ids[..., 0].max() >= len(pos) or vt.max() >= len(tex):
        return parse_obj_plain(text)  # the reference reader names the bad index
    corners = np.stack([ids[..., 0], vt], axis=-1).reshape(-1, 2)

    faces = len(f_lines)
    named: dict[str, dict[str, int]] = {"o": {}, "g": {}, "usemtl": {}}
    per_face = {}
    for key in named:
        marks = [(at, name) for at, k, name in events if k == key]
        table = named[key]
        if not marks or marks[0][0] > 0:  # faces before the first statement: the unnamed one
            marks.insert(0, (0, ""))
        values = [table.setdefault(name, len(table)) for _, name in marks]
        starts = np.array([at for at, _ in marks], dtype=np.int64)
        per_face[key] = np.asarray(values, dtype=np.int64)[
            np.searchsorted(starts, np.arange(faces), side="right") - 1
        ]
    return _Parsed(
        pos,
        tex,
        corners,
        per_face["o"],
        per_face["g"],
        per_face["usemtl"],
        list(named["o"]),
        list(named["g"]),
        list(named["usemtl"]),
        mtllibs,
    )


INDENTED_FACE = re.compile(rb"\n[ \t]+f[ \t]")
# what str.splitlines() breaks lines at, and str.strip() strips before a statement, as same-length
# bytes: the reader splits the decoded text so, and the count must see the lines it sees
_LINE_BREAKS = bytes.maketrans(b"\r\x0b\x0c\x1c\x1d\x1e", b"\n\n\n\n\n\n")
_WIDE = ((b"\xc2\x85", b" \n"), (b"\xe2\x80\xa8", b"  \n"), (b"\xe2\x80\xa9", b"  \n"), (b"\xc2\xa0", b"  "))


def _as_lines(data: bytes) -> bytes:
    data = data.translate(_LINE_BREAKS)
    for wide, narrow in _WIDE:
        if wide in data:
            data = data.replace(wide, narrow)
    return data


def _faces_in(lines: bytes) -> int:
    return lines.count(b"\nf ") + lines.count(b"\nf\t") + len(INDENTED_FACE.findall(lines))


def count_face_statements(path: Path, stop_after: int | None = None, block: int = 1 << 20) -> int:
    """The ``f`` statements of an OBJ file (each one face or more once fanned), counted in its bytes a
    block at a time, so that the face limit applies before anything is parsed; the count stops once
    it passes ``stop_after``. Lines break where the reader's ``splitlines`` breaks them."""
    count, carry = 0, b"\n"  # every line start follows a newline, the first one included
    with open(path, "rb") as fh:
        while data := fh.read(block):
            data = _as_lines(carry + data)  # same length: a sequence cut at the block's end is kept whole
            cut = data.rfind(b"\n")  # the last line may go on in the next block: it starts the carry
            count += _faces_in(data[:cut])
            carry = data[cut:]
            if len(carry) > block:  # one long line: only its start says whether it is a face
                carry = carry[:64]
            if stop_after is not None and count > stop_after:
                return count
    return count + _faces_in(carry + b"\n")


def join_continued_lines(text: str) -> str:
    """An OBJ line that ends in a backslash goes on in the next line (the format allows it)."""
    return re.sub(r"\\[ \t]*\r?\n", " ", text) if "\\" in text else text


def _read_mtllibs(mtllibs: list[str], resolver, once: _ReadOnce, limits) -> tuple[dict[str, list[str]], dict]:
    """The MTL files the OBJ names, in order (a missing one is skipped): (blocks, mtl_materials).

    blocks: {material name: its MTL lines} (:func:`parse_mtl_blocks`); mtl_materials: trimesh's
    {material name: SimpleMaterial keyword arguments}, its images read through ``once`` only when
    ``limits`` wants textures. A later file's material replaces an earlier one of the same name."""
    import trimesh.exchange.obj as tobj

    blocks: dict[str, list[str]] = {}
    mtl_materials: dict = {}
    for lib in mtllibs:
        try:
            data = resolver.get(lib)
        except Exception:  # a missing MTL leaves the default material, as other readers do
            continue
        mtl_text = data.decode("utf-8", errors="replace")
        blocks.update(parse_mtl_blocks(mtl_text))
        # images are read only when textures are wanted (the API's validation checks geometry alone)
        textures = limits is None or limits.textures
        from PIL import Image

        try:
            mtl_materials.update(tobj.parse_mtl(mtl_text, resolver=once if textures else None))
        except Image.DecompressionBombError as exc:  # Pillow's own cap, twice the pixel limit
            raise MeshError(f"a texture of {lib!r} is too large: {exc}", code="image_too_large") from exc
    return blocks, mtl_materials


def _read_map_files(
    blocks: dict[str, list[str]], resolver, wanted: bool
) -> tuple[dict[str, bytes], dict[str, bytes]]:
    """The files the MTL blocks' map statements name, read through ``resolver``: (files, kd_files).

    files: {relative name: bytes} of the maps besides ``map_Kd``; kd_files: the same for the
    ``map_Kd`` files, read only when ``wanted`` (textures are). Names that leave the folder (``..``
    or absolute) and files that cannot be read are left out."""
    files: dict[str, bytes] = {}
    kd_files: dict[str, bytes] = {}
    for lines in blocks.values():
        for line in lines:
            ref = map_file(line)
            kd = bool(ref) and line.split()[0].lower() == "map_kd"
            inside = (
                bool(ref) and not re.search(r"(^|/)\.\.(/|$)", ref) and not PurePosixPath(ref).is_absolute()
            )
            if kd and wanted and inside and ref not in kd_files:
                with contextlib.suppress(Exception):  # a missing map: the slot keeps its line, as before
                    kd_files[ref] = resolver.get(ref)
            if ref and not kd and ref not in files:
                if re.search(r"(^|/)\.\.(/|$)", ref) or PurePosixPath(ref).is_absolute():
                    continue
                try:
                    files[ref] = resolver.get(ref)
                except Exception:
                    continue
    return files, kd_files


def _slot_materials(
    slots: list[str], mtl_materials: dict, blocks: dict[str, list[str]], decoded: DecodedImages
) -> list:
    """One :class:`engine.meshdata.Material` per ``usemtl`` slot, in slot order: its MTL base colour
    (``Kd`` times ``map_Kd``, the image decoded through ``decoded`` under its caps), or a default
    white material named after the slot when no MTL defines it."""
    import trimesh

    from engine.meshdata import Material, as_rgba, material_of

    materials = []
    for slot_name in slots:
        kwargs = dict(mtl_materials.get(slot_name, {}))
        if not kwargs:
            materials.append(Material(name=slot_name or "default"))
            continue
        kwargs.pop("name", None)
        image = kwargs.get("image")
        if image is not None:
            ref = next((map_file(line) for line in blocks.get(slot_name, []) if _is_map_kd(line)), None)
            kwargs["image"] = decoded.decode(
                ("file", ref) if ref else ("material", slot_name),
                image.size,
                f"the texture of material {slot_name!r}",
                lambda image=image: as_rgba(image),
            )
        simple = trimesh.visual.material.SimpleMaterial(name=slot_name, **kwargs)
        materials.append(material_of(trimesh.visual.TextureVisuals(material=simple), slot_name))
    return materials


def load_obj(path: Path, resolver, name: str, *, limits=None):
    """Read an OBJ (with its MTL and images through ``resolver``) into a Mesh with ``obj`` layout.
    ``limits`` (:class:`engine.io.mesh.MeshLimits`): the face limit (checked on the bytes before parsing),
    the decoded-pixel cap, or no images at all."""
    from engine.meshdata import Mesh

    if limits is not None:
        statements = count_face_statements(path, stop_after=limits.max_faces)
        if statements > limits.max_faces:
            raise MeshError(
                f"the mesh has more than {limits.max_faces} faces (the limit)",
                code="too_many_faces",
            )
    text = join_continued_lines(path.read_bytes().decode("utf-8", errors="replace"))
    parsed = parse_obj(text)
    if limits is not None and len(parsed.slots) > limits.max_materials:
        raise too_many_materials(len(parsed.slots), limits.max_materials)
    if not len(parsed.corners):
        raise MeshError("the file has no triangle faces (a point cloud or lines?)", code="no_faces")
    pairs = parsed.corners
    key = pairs[:, 0] * (len(parsed.texcoords) + 1) + (pairs[:, 1] + 1)
    unique_keys, inverse = np.unique(key, return_inverse=True)
    vi, ti = unique_keys // (len(parsed.texcoords) + 1), unique_keys % (len(parsed.texcoords) + 1) - 1
    vertices = parsed.positions[vi]
    uv = None
    if len(parsed.texcoords) and (ti >= 0).any():
        uv = np.where((ti >= 0)[:, None], parsed.texcoords[np.maximum(ti, 0)], np.nan)
    objects, groups, slots, mtllibs = parsed.objects, parsed.groups, parsed.slots, parsed.mtllibs
    face_obj, face_grp, face_mat = parsed.face_object, parsed.face_group, parsed.face_slot

    once = _ReadOnce(resolver)
    decoded = DecodedImages(
        limits.max_image_pixels if limits is not None else 2**62,
        limits.max_total_image_pixels if limits is not None else 2**62,
    )
    blocks, mtl_materials = _read_mtllibs(mtllibs, resolver, once, limits)
    files, kd_files = _read_map_files(blocks, resolver, limits is None or limits.textures)
    materials = _slot_materials(slots, mtl_materials, blocks, decoded)
    notes = ()
    if not len(parsed.texcoords) and re.search(r"(?m)^[ \t]*f[ \t]+-?\d+/-?\d", text):
        notes = ("the faces name texture vertices but the file has none (no vt lines): read without UVs",)
    layout = ObjLayout(
        tuple(objects),
        tuple(groups),
        np.asarray(face_obj, dtype=np.int64),
        np.asarray(face_grp, dtype=np.int64),
        blocks,
        files,
        notes,
        kd_files,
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


def mtl_text(mesh, layout: ObjLayout, maps: dict[int, dict[str, str]]) -> str:
    """The MTL: each slot's input block with its other maps and values; a slot in ``maps`` ({slot:
    {map statement: file name}}) gets ``Kd`` white and its generated files in place of its own
    statements of those maps (slots without one keep theirs)."""
    out = ["# meshtex"]
    for slot, material in enumerate(mesh.materials):
        block = layout.mtl.get(material.name, [])
        out.append(f"newmtl {material.name}")
        if slot in maps:
            replaced = {"kd"} | {statement.lower() for statement in maps[slot]}
            out += [ln for ln in block if ln.split()[0].lower() not in replaced]
            out += ["Kd 1 1 1"] + [f"{statement} {file}" for statement, file in maps[slot].items()]
        else:
            out += block or ["Kd 1 1 1"]
        out.append("")
    return "\n".join(out)
