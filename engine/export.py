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


def obj_zip_bytes(
    mesh: Mesh,
    texture: torch.Tensor | np.ndarray,
    *,
    stem: str = "model",
    layout=None,
    textures: dict | None = None,
    geometry: Mesh | None = None,
) -> bytes:
    """A zip of ``stem``.obj, ``stem``.mtl and texture.png (1-based OBJ indices, v up UVs).

    With an OBJ input's ``layout`` (:class:`engine.obj.ObjLayout`) the OBJ keeps its objects, groups
    and material slots, and the MTL each slot's other maps (copied into the zip) and values. With
    ``textures`` ({slot: (3, T, T)}), each slot's ``map_Kd`` names its own texture, baked in the UVs of
    ``geometry`` (the mesh as loaded); otherwise every slot's names texture.png on ``mesh``'s UVs.
    """
    if layout is None:
        if mesh.uv is None or not np.isfinite(mesh.uv).all():
            raise ValueError("mesh must have complete UVs to export a textured OBJ")
        lines = [f"mtllib {stem}.mtl", "o meshtex"]
        lines += [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in mesh.vertices]
        lines += [f"vt {u:.9g} {v:.9g}" for u, v in mesh.uv]
        lines.append("usemtl meshtex")
        lines += [f"f {a}/{a} {b}/{b} {c}/{c}" for a, b, c in (mesh.faces + 1)]
        mtl = "newmtl meshtex\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nd 1\nillum 1\nmap_Kd texture.png\n"
        images = {"texture.png": texture}
        obj, files = "\n".join(lines) + "\n", {}
    else:
        from engine.obj import mtl_text, obj_text

        geo = geometry if textures and geometry is not None else mesh
        if not textures and (mesh.uv is None or not np.isfinite(mesh.uv).all()):
            raise ValueError("mesh must have complete UVs to export a textured OBJ")
        if textures:
            first = {}  # slots that share a texture share its file
            for slot in sorted(textures):
                first.setdefault(id(textures[slot]), slot)
            names = {slot: f"texture_{first[id(textures[slot])]}.png" for slot in sorted(textures)}
            images = {names[slot]: textures[slot] for slot in names}
        else:
            names = dict.fromkeys(range(len(mesh.materials)), "texture.png")
            images = {"texture.png": texture}
        obj, mtl = obj_text(geo, layout, mtllib=f"{stem}.mtl"), mtl_text(geo, layout, names)
        files = {name: data for name, data in layout.files.items() if name not in images}
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        zf.writestr(f"{stem}.obj", obj)
        zf.writestr(f"{stem}.mtl", mtl)
        for name, image in images.items():
            zf.writestr(name, png_bytes(texture_image(image)))
        for name, data in files.items():
            zf.writestr(name, data)
    return buf.getvalue()


def obj_structure(result) -> dict:
    """:func:`obj_zip_bytes`' keyword arguments that keep an OBJ input's structure (none otherwise)."""
    mesh = result.mesh
    if mesh.obj is None:
        return {}
    if mesh.scene is None and result.material_textures and result.source is not None:
        return {"layout": mesh.obj, "textures": result.material_textures, "geometry": result.source}
    return {"layout": mesh.obj}


def scene_glb_bytes(
    scene,
    textures: dict[int, torch.Tensor | np.ndarray],
    *,
    plan=None,
    atlas: torch.Tensor | np.ndarray | None = None,
) -> bytes:
    """The input binary glTF of ``scene`` (:class:`engine.scene.SceneMap`) as an edit.

    Each material in ``textures`` gets its generated image as ``baseColorTexture`` (on the TEXCOORD set
    its base colour used) and a white ``baseColorFactor``. Each primitive that ``plan``
    (:class:`engine.scene_uv.SceneUV`) unwrapped gets the ``atlas``: its vertex attributes (and morph
    targets) are re-indexed at the atlas seams, the atlas UVs added as a new TEXCOORD set (the old ones
    kept), and its material pointed at the atlas (a copy of the material when other primitives still
    use it with their own UVs). Every other node, mesh, primitive, material property, extension,
    animation and skin is the input's; the input's binary buffer is kept byte for byte, new data is
    appended after it."""
    import copy
    import json
    import struct

    from pygltflib import GLTF2

    from engine.scene import _glb_parts, read_accessor

    json_chunk, blob = _glb_parts(scene.source)
    doc = json.loads(json_chunk)  # edited as JSON, so every value and default stays as it was written
    reader = GLTF2.from_json(json_chunk.decode("utf-8"))  # only to read accessors
    out = bytearray(blob)
    buffers = doc.setdefault("buffers", [])
    if not buffers:
        buffers.append({"byteLength": 0})

    def listed(key: str) -> list:
        return doc.setdefault(key, [])

    def append(data: bytes, *, stride: int | None = None, target: int | None = None) -> int:
        out.extend(b"\x00" * (-len(out) % 4))
        view = {"buffer": 0, "byteOffset": len(out), "byteLength": len(data)}
        if stride is not None:
            view["byteStride"] = stride
        if target is not None:
            view["target"] = target
        listed("bufferViews").append(view)
        out.extend(data)
        return len(doc["bufferViews"]) - 1

    samplers = listed("samplers")
    samplers.append({"magFilter": 9729, "minFilter": 9987, "wrapS": 10497, "wrapT": 10497})
    sampler = len(samplers) - 1

    def add_texture(texture, name: str) -> int:
        view = append(png_bytes(texture_image(texture)))
        listed("images").append({"bufferView": view, "mimeType": "image/png", "name": name})
        listed("textures").append({"sampler": sampler, "source": len(doc["images"]) - 1})
        return len(doc["textures"]) - 1

    def point(mat: dict, texture: int, texcoord: int) -> None:
        pbr = mat.setdefault("pbrMetallicRoughness", {})
        # the bake used the raw TEXCOORD set, so a KHR_texture_transform of the old texture does not apply
        pbr["baseColorTexture"] = {"index": texture, **({"texCoord": texcoord} if texcoord else {})}
        pbr["baseColorFactor"] = [1.0, 1.0, 1.0, 1.0]

    materials = listed("materials")
    added: dict[int, int] = {}  # one image for a texture that several materials share
    for material, texture in sorted(textures.items()):
        mat = materials[material]
        old = mat.get("pbrMetallicRoughness", {}).get("baseColorTexture") or {}
        if id(texture) not in added:
            added[id(texture)] = add_texture(texture, f"meshtex {mat.get('name') or material}")
        point(mat, added[id(texture)], int(old.get("texCoord", 0)))

    unwrapped = [k for k, p in enumerate(plan.primitives) if p.mode == "unwrap"] if plan else []
    if unwrapped and atlas is not None:
        atlas_index = add_texture(atlas, "meshtex atlas")
        accessors = listed("accessors")

        def gathered(accessor: int, vmap: np.ndarray, target: int | None) -> int:
            acc = accessors[accessor]
            data = read_accessor(reader, blob, accessor, raw=True)[vmap]
            rows = data.astype(data.dtype.newbyteorder("<")).tobytes()
            item = data.dtype.itemsize * data.shape[1]
            stride = None
            if target == 34962 and item % 4:  # vertex attributes are 4-byte aligned per element
                stride = item + (-item % 4)
                padded = np.zeros((len(data), stride), np.uint8)
                padded[:, :item] = np.frombuffer(rows, np.uint8).reshape(len(data), item)
                rows = padded.tobytes()
            new = {
                "bufferView": append(rows, stride=stride, target=target),
                "componentType": acc["componentType"],
                "count": len(data),
                "type": acc["type"],
            }
            if acc.get("normalized"):
                new["normalized"] = True
            if "min" in acc and len(data):
                new["min"], new["max"] = data.min(0).tolist(), data.max(0).tolist()
            accessors.append(new)
            return len(accessors) - 1

        def new_accessor(array: np.ndarray, component: int, kind: str, target: int) -> int:
            view = append(array.tobytes(), target=target)
            accessors.append(
                {"bufferView": view, "componentType": component, "count": len(array), "type": kind}
            )
            return len(accessors) - 1

        kept_materials = {
            scene.primitives[k].material for k, p in enumerate(plan.primitives) if p.mode != "unwrap"
        }
        atlas_material: dict[tuple[int | None, int], int] = {}
        for k in unwrapped:
            info, p = scene.primitives[k], plan.primitives[k]
            prim = doc["meshes"][info.mesh]["primitives"][info.index]
            attrs = prim["attributes"]
            for name, accessor in list(attrs.items()):
                attrs[name] = gathered(accessor, p.vertex_map, 34962)
            for target in prim.get("targets") or []:
                for name, accessor in list(target.items()):
                    target[name] = gathered(accessor, p.vertex_map, 34962)
            uv = p.uv.astype(np.float32).copy()
            uv[:, 1] = 1.0 - uv[:, 1]  # glTF's v runs down the image
            attrs[f"TEXCOORD_{p.texcoord}"] = new_accessor(uv, 5126, "VEC2", 34962)
            big = len(p.vertex_map) > 65535
            idx = p.faces.astype(np.uint32 if big else np.uint16).reshape(-1, 1)
            prim["indices"] = new_accessor(idx, 5125 if big else 5123, "SCALAR", 34963)
            prim["mode"] = 4
            key = (info.material, p.texcoord)
            if key not in atlas_material:
                if info.material is None:
                    materials.append({"name": "meshtex atlas", "doubleSided": True})
                    mat_index = len(materials) - 1
                elif info.material in kept_materials or any(m == info.material for m, _ in atlas_material):
                    materials.append(copy.deepcopy(materials[info.material]))
                    mat_index = len(materials) - 1
                    base = materials[info.material].get("name") or f"material_{info.material}"
                    materials[mat_index]["name"] = f"{base} (meshtex atlas)"
                else:
                    mat_index = info.material
                point(materials[mat_index], atlas_index, p.texcoord)
                atlas_material[key] = mat_index
            prim["material"] = atlas_material[key]

    out.extend(b"\x00" * (-len(out) % 4))
    buffers[0]["byteLength"] = len(out)
    body = json.dumps(doc, separators=(",", ":")).encode("utf-8")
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
