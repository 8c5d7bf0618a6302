"""Stage 9, export: GLB (glTF 2.0, PBR baseColorTexture as an sRGB PNG), an OBJ+MTL+PNG zip, PNGs.

Outputs keep the input's coordinates and face order; vertices are those of the UV layout (split at
seams, as glTF needs one UV per vertex).
"""

from __future__ import annotations

import io
import os
import zipfile
from pathlib import Path

import numpy as np
import torch

from engine.mesh import Mesh
from engine.render import tensor_to_image


def texture_image(texture: torch.Tensor | np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 from a (3, T, T) float tensor in [0, 1] (or pass an image through)."""
    if isinstance(texture, torch.Tensor):
        return tensor_to_image(texture)
    return np.asarray(texture, np.uint8)[..., :3]


def png_bytes(image: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.asarray(image, np.uint8)).save(buf, format="PNG", optimize=False)
    return buf.getvalue()


def atomic_write(path: str | os.PathLike[str], data: bytes) -> None:
    """Write then rename, so a reader never sees half a file."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def glb_bytes(mesh: Mesh, texture: torch.Tensor | np.ndarray, *, name: str = "meshtex") -> bytes:
    """A binary glTF 2.0 of the mesh with ``texture`` as its PBR base colour (unlit-looking: metal 0)."""
    import trimesh
    from PIL import Image

    if mesh.uv is None or not np.isfinite(mesh.uv).all():
        raise ValueError("mesh must have complete UVs to export a textured GLB")
    material = trimesh.visual.material.PBRMaterial(
        name=name,
        baseColorTexture=Image.fromarray(texture_image(texture)),
        baseColorFactor=[255, 255, 255, 255],
        metallicFactor=0.0,
        roughnessFactor=1.0,
        doubleSided=True,
    )
    tm = trimesh.Trimesh(
        vertices=mesh.vertices,
        faces=mesh.faces,
        visual=trimesh.visual.TextureVisuals(uv=mesh.uv, material=material),
        process=False,
        validate=False,
    )
    return tm.export(file_type="glb")


def obj_zip_bytes(mesh: Mesh, texture: torch.Tensor | np.ndarray, *, stem: str = "model") -> bytes:
    """A zip of ``stem``.obj, ``stem``.mtl and texture.png (1-based OBJ indices, v up UVs)."""
    if mesh.uv is None or not np.isfinite(mesh.uv).all():
        raise ValueError("mesh must have complete UVs to export a textured OBJ")
    lines = [f"mtllib {stem}.mtl", "o meshtex"]
    lines += [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in mesh.vertices]
    lines += [f"vt {u:.9g} {v:.9g}" for u, v in mesh.uv]
    lines.append("usemtl meshtex")
    lines += [f"f {a}/{a} {b}/{b} {c}/{c}" for a, b, c in (mesh.faces + 1)]
    mtl = "newmtl meshtex\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nd 1\nillum 1\nmap_Kd texture.png\n"
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        zf.writestr(f"{stem}.obj", "\n".join(lines) + "\n")
        zf.writestr(f"{stem}.mtl", mtl)
        zf.writestr("texture.png", png_bytes(texture_image(texture)))
    return buf.getvalue()


def scene_glb_bytes(scene, textures: dict[int, torch.Tensor | np.ndarray]) -> bytes:
    """The input binary glTF of ``scene`` (:class:`engine.scene.SceneMap`) as an edit: each material in
    ``textures`` gets its generated image as ``baseColorTexture`` (on the TEXCOORD set its base colour
    used) and a white ``baseColorFactor``; every other node, mesh, primitive, material property,
    extension, animation and skin is the input's. The input's binary buffer is kept byte for byte; the
    new PNGs are appended after it."""
    import struct

    from pygltflib import (
        GLTF2,
        Buffer,
        BufferView,
        Image,
        PbrMetallicRoughness,
        Sampler,
        Texture,
        TextureInfo,
    )

    from engine.scene import _glb_parts

    json_chunk, blob = _glb_parts(scene.source)
    doc = GLTF2.from_json(json_chunk.decode("utf-8"))
    out = bytearray(blob)
    if not doc.buffers:
        doc.buffers.append(Buffer(byteLength=0))
    sampler = len(doc.samplers)
    doc.samplers.append(Sampler(magFilter=9729, minFilter=9987, wrapS=10497, wrapT=10497))
    for material, texture in sorted(textures.items()):
        png = png_bytes(texture_image(texture))
        out += b"\x00" * (-len(out) % 4)
        doc.bufferViews.append(BufferView(buffer=0, byteOffset=len(out), byteLength=len(png)))
        out += png
        mat = doc.materials[material]
        doc.images.append(
            Image(
                bufferView=len(doc.bufferViews) - 1,
                mimeType="image/png",
                name=f"meshtex {mat.name or material}",
            )
        )
        doc.textures.append(Texture(sampler=sampler, source=len(doc.images) - 1))
        pbr = mat.pbrMetallicRoughness or PbrMetallicRoughness()
        old = pbr.baseColorTexture
        # the bake used the raw TEXCOORD set, so a KHR_texture_transform of the old texture does not apply
        pbr.baseColorTexture = TextureInfo(
            index=len(doc.textures) - 1, texCoord=(old.texCoord or 0) if old else 0
        )
        pbr.baseColorFactor = [1.0, 1.0, 1.0, 1.0]
        mat.pbrMetallicRoughness = pbr
    out += b"\x00" * (-len(out) % 4)
    doc.buffers[0].byteLength = len(out)
    body = doc.gltf_to_json(separators=(",", ":"), indent=None).encode("utf-8")
    body += b" " * (-len(body) % 4)
    total = 12 + 8 + len(body) + 8 + len(out)
    return b"".join(
        [
            struct.pack("<4sII", b"glTF", 2, total),
            struct.pack("<II", len(body), 0x4E4F534A),
            body,
            struct.pack("<II", len(out), 0x004E4942),
            bytes(out),
        ]
    )
