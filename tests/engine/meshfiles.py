"""Write generated meshes to files in every supported format (test helpers)."""

from __future__ import annotations

import io
import zipfile
from pathlib import Path

import numpy as np
from PIL import Image

from engine.meshdata import Mesh


def write_obj_bundle(mesh: Mesh, folder: Path, stem: str = "model", texture_name: str = "tex.png") -> Path:
    """OBJ + MTL + PNG in ``folder``; returns the OBJ path."""
    folder.mkdir(parents=True, exist_ok=True)
    lines = [f"mtllib {stem}.mtl"]
    lines += [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in mesh.vertices]
    lines += [f"vt {u:.9g} {v:.9g}" for u, v in mesh.uv]
    lines.append("usemtl skin")
    lines += [f"f {a}/{a} {b}/{b} {c}/{c}" for a, b, c in mesh.faces + 1]
    (folder / f"{stem}.obj").write_text("\n".join(lines) + "\n")
    (folder / f"{stem}.mtl").write_text(f"newmtl skin\nKd 1 1 1\nmap_Kd {texture_name}\n")
    Image.fromarray(mesh.materials[0].image).save(folder / texture_name)
    return folder / f"{stem}.obj"


def zip_folder(folder: Path, target: Path) -> Path:
    with zipfile.ZipFile(target, "w") as zf:
        for path in sorted(folder.rglob("*")):
            if path.is_file():
                zf.write(path, path.relative_to(folder).as_posix())
    return target


def trimesh_of(mesh: Mesh):
    import trimesh

    material = trimesh.visual.material.PBRMaterial(baseColorTexture=Image.fromarray(mesh.materials[0].image))
    return trimesh.Trimesh(
        mesh.vertices,
        mesh.faces,
        visual=trimesh.visual.TextureVisuals(uv=mesh.uv, material=material),
        process=False,
    )


def write_format(mesh: Mesh, path: Path) -> Path:
    """Export geometry (and for GLB, the texture) in the format of ``path``'s suffix."""
    tm = trimesh_of(mesh)
    fmt = path.suffix.lstrip(".")
    if fmt in ("ply", "stl", "off"):
        import trimesh

        tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    data = tm.export(file_type=fmt)
    path.write_bytes(data if isinstance(data, bytes) else data.encode())
    return path


def png(image: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="PNG")
    return buf.getvalue()


def _ramp_png(color, path: Path) -> None:
    ramp = np.linspace(0.5, 1.0, 8)[None, :, None] * np.asarray(color)[None, None, :]
    Image.fromarray(np.repeat(ramp, 8, axis=0).astype(np.uint8)).save(path)


def write_two_slot_obj(folder: Path) -> Path:
    """Two tori, each its own object, group and material, each with its own 0..1 UV layout; the MTL
    has a normal map and specular values besides map_Kd. Returns the OBJ's path in ``folder``."""
    from engine.io.samples import torus

    lines, offset = ["# two slots", "mtllib parts.mtl"], 0
    for name, group, material, shift in (("body", "shell", "paint", 0.0), ("wheel", "rim", "rubber", 2.5)):
        t = torus(major=1.0, minor=0.3, segments=12, rings=6, texture_size=8)
        lines += [f"o {name}", f"g {group}"]
        lines += [f"v {x + shift} {y} {z}" for x, y, z in t.vertices]
        lines += [f"vt {u} {v}" for u, v in t.uv]
        lines.append(f"usemtl {material}")
        lines += [f"f {a}/{a} {b}/{b} {c}/{c}" for a, b, c in t.faces + 1 + offset]
        offset += len(t.vertices)
    (folder / "parts.obj").write_text("\n".join(lines) + "\n")
    (folder / "parts.mtl").write_text(
        "newmtl paint\nKd 0.8 0.1 0.1\nKs 0.5 0.5 0.5\nNs 40\nmap_Kd paint.png\n"
        "map_Bump -bm 0.7 normal.png\n\n"
        "newmtl rubber\nKd 0.1 0.1 0.1\nd 0.9\nillum 2\n"
    )
    _ramp_png((200, 30, 30), folder / "paint.png")
    _ramp_png((128, 128, 255), folder / "normal.png")
    return folder / "parts.obj"


def glb_with(doc_update: dict, mesh: Mesh) -> bytes:
    """A GLB of ``mesh`` whose JSON chunk gets ``doc_update`` merged in (re-padded, lengths fixed)."""
    import json
    import struct

    from engine.io.glb import mesh_glb_bytes

    data = mesh_glb_bytes(mesh, mesh.materials[0].image[..., :3])
    json_len = struct.unpack("<I", data[12:16])[0]
    doc = {**json.loads(data[20 : 20 + json_len]), **doc_update}
    body = json.dumps(doc).encode()
    body += b" " * (-len(body) % 4)
    rest = data[20 + json_len :]
    head = struct.pack("<4sII", b"glTF", 2, 12 + 8 + len(body) + len(rest))
    return head + struct.pack("<II", len(body), 0x4E4F534A) + body + rest
