"""A generated glTF scene for the scene tests: a 3-level node hierarchy with names and extras, one
mesh instanced 3 times with different transforms, two materials with a base colour and a normal map each
(and other properties and an extension), all in one binary buffer."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
from PIL import Image

from engine.io.samples import torus


def _png(color: tuple[int, int, int], size: int = 16) -> bytes:
    img = Image.new("RGB", (size, size), color)
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    return buf.getvalue()


def write_scene_glb(path: Path, *, wheel_uv: bool = True) -> Path:
    """Write the scene to ``path`` and return it. The body has normals, the wheel vertex colours (3
    unsigned bytes, so re-indexed copies need a padded stride); ``wheel_uv=False`` leaves the wheel
    without TEXCOORD_0."""
    from pygltflib import (
        GLTF2,
        Accessor,
        Attributes,
        Buffer,
        BufferView,
        Material,
        Mesh,
        Node,
        NormalMaterialTexture,
        PbrMetallicRoughness,
        Primitive,
        Scene,
        Texture,
        TextureInfo,
    )
    from pygltflib import Image as GImage

    blob = bytearray()
    doc = GLTF2(asset={"version": "2.0", "generator": "meshtex tests"})

    def add_view(data: bytes, target: int | None = None) -> int:
        blob.extend(b"\x00" * (-len(blob) % 4))
        doc.bufferViews.append(
            BufferView(buffer=0, byteOffset=len(blob), byteLength=len(data), target=target)
        )
        blob.extend(data)
        return len(doc.bufferViews) - 1

    def add_accessor(array: np.ndarray, kind: str, component: int, target: int, minmax: bool = False) -> int:
        view = add_view(array.tobytes(), target)
        extra = {"min": array.min(0).tolist(), "max": array.max(0).tolist()} if minmax else {}
        doc.accessors.append(
            Accessor(bufferView=view, componentType=component, count=len(array), type=kind, **extra)
        )
        return len(doc.accessors) - 1

    def add_mesh(name: str, major: float, minor: float, material: int, uvs: bool, extra: str) -> int:
        t = torus(major=major, minor=minor, segments=16, rings=8, texture_size=8)
        pos = add_accessor(t.vertices.astype(np.float32), "VEC3", 5126, 34962, minmax=True)
        attrs = Attributes(POSITION=pos)
        if uvs:
            uv = t.uv.astype(np.float32).copy()
            uv[:, 1] = 1.0 - uv[:, 1]  # glTF's v runs down
            attrs.TEXCOORD_0 = add_accessor(uv, "VEC2", 5126, 34962)
        if extra == "normals":
            ring = t.vertices * [1.0, 0.0, 1.0]
            n = t.vertices - major * ring / np.linalg.norm(ring, axis=1)[:, None]
            n /= np.linalg.norm(n, axis=1)[:, None]
            attrs.NORMAL = add_accessor(n.astype(np.float32), "VEC3", 5126, 34962)
        else:
            rgb = np.zeros((len(t.vertices), 4), np.uint8)  # 3 bytes each, in a 4-byte stride
            rgb[:, :3] = (np.abs(t.vertices) / np.abs(t.vertices).max() * 255).astype(np.uint8)
            view = add_view(rgb.tobytes(), 34962)
            doc.bufferViews[view].byteStride = 4
            doc.accessors.append(
                Accessor(bufferView=view, componentType=5121, normalized=True, count=len(rgb), type="VEC3")
            )
            attrs.COLOR_0 = len(doc.accessors) - 1
        idx = add_accessor(t.faces.astype(np.uint32).reshape(-1, 1), "SCALAR", 5125, 34963)
        prim = Primitive(attributes=attrs, indices=idx, material=material)
        doc.meshes.append(Mesh(name=name, primitives=[prim]))
        return len(doc.meshes) - 1

    def add_texture(color: tuple[int, int, int], name: str) -> int:
        doc.images.append(GImage(bufferView=add_view(_png(color)), mimeType="image/png", name=name))
        doc.textures.append(Texture(source=len(doc.images) - 1))
        return len(doc.textures) - 1

    paint_base, paint_normal = (
        add_texture((200, 40, 40), "paint_base"),
        add_texture((128, 128, 255), "paint_n"),
    )
    rubber_base, rubber_normal = (
        add_texture((30, 30, 30), "rubber_base"),
        add_texture((120, 130, 250), "rubber_n"),
    )
    doc.materials = [
        Material(
            name="paint",
            pbrMetallicRoughness=PbrMetallicRoughness(
                baseColorTexture=TextureInfo(index=paint_base),
                baseColorFactor=[0.9, 0.8, 0.7, 1.0],
                metallicFactor=0.3,
                roughnessFactor=0.6,
            ),
            normalTexture=NormalMaterialTexture(index=paint_normal, scale=0.8),
            emissiveFactor=[0.1, 0.0, 0.0],
            extensions={"KHR_materials_emissive_strength": {"emissiveStrength": 2.0}},
            extras={"studio_id": "P-17"},
        ),
        Material(
            name="rubber",
            pbrMetallicRoughness=PbrMetallicRoughness(
                baseColorTexture=TextureInfo(index=rubber_base), metallicFactor=0.0, roughnessFactor=0.9
            ),
            normalTexture=NormalMaterialTexture(index=rubber_normal),
            alphaMode="MASK",
            alphaCutoff=0.4,
            doubleSided=True,
        ),
    ]
    body = add_mesh("body", 1.0, 0.35, 0, True, "normals")
    wheel = add_mesh("wheel", 0.3, 0.12, 1, wheel_uv, "colors")
    doc.nodes = [
        Node(name="root", children=[1, 2], translation=[0.0, 0.5, 0.0], extras={"lod": 0}),
        Node(name="body", mesh=body, rotation=[0.0, 0.0, 0.0, 1.0]),
        Node(name="rig", children=[3, 4, 5], scale=[1.0, 1.0, 1.0]),
        Node(name="wheel_front", mesh=wheel, translation=[1.2, -0.4, 0.8]),
        Node(
            name="wheel_back",
            mesh=wheel,
            translation=[-1.2, -0.4, 0.8],
            rotation=[0.0, 0.7071068, 0.0, 0.7071068],
        ),
        Node(name="wheel_spare", mesh=wheel, translation=[0.0, 0.6, -1.1], scale=[1.3, 1.3, 1.3]),
    ]
    doc.scenes = [Scene(name="truckish", nodes=[0])]
    doc.scene = 0
    doc.extensionsUsed = ["KHR_materials_emissive_strength"]
    blob.extend(b"\x00" * (-len(blob) % 4))
    doc.buffers = [Buffer(byteLength=len(blob))]
    doc.set_binary_blob(bytes(blob))
    doc.save_binary(str(path))
    return path
