"""A corpus of hostile and broken uploads, generated: 31 categories, 15 variants each (465 files), or
a spread of fewer variants per category (the first, the last and evenly between).

python -m service.testing.hostile_corpus OUT_DIR [PER_CATEGORY]   # writes them, prints a line per category
"""

from __future__ import annotations

import io
import json
import random
import struct
import sys
import zipfile
from pathlib import Path

import numpy as np

TRI = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"


def glb_of(doc: dict, blob: bytes = b"", *, json_bytes: bytes | None = None) -> bytes:
    body = json_bytes if json_bytes is not None else json.dumps(doc).encode()
    body += b" " * (-len(body) % 4)
    blob += b"\x00" * (-len(blob) % 4)
    chunks = struct.pack("<II", len(body), 0x4E4F534A) + body
    if blob:
        chunks += struct.pack("<II", len(blob), 0x004E4942) + blob
    return struct.pack("<4sII", b"glTF", 2, 12 + len(chunks)) + chunks


def triangle_doc(count: int = 3, index_count: int = 3, **extra) -> tuple[dict, bytes]:
    pos = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32).tobytes()
    idx = np.array([0, 1, 2], np.uint16).tobytes() + b"\x00\x00"
    doc = {
        "asset": {"version": "2.0"},
        "buffers": [{"byteLength": len(pos) + len(idx)}],
        "bufferViews": [
            {"buffer": 0, "byteOffset": 0, "byteLength": len(pos)},
            {"buffer": 0, "byteOffset": len(pos), "byteLength": len(idx)},
        ],
        "accessors": [
            {
                "bufferView": 0,
                "componentType": 5126,
                "count": count,
                "type": "VEC3",
                "min": [0, 0, 0],
                "max": [1, 1, 0],
            },
            {"bufferView": 1, "componentType": 5123, "count": index_count, "type": "SCALAR"},
        ],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "indices": 1}]}],
        "nodes": [{"mesh": 0}],
        "scenes": [{"nodes": [0]}],
        "scene": 0,
        **extra,
    }
    return doc, pos + idx


def scan_bomb(repeats: int, size: int = 64) -> bytes:
    """A progressive JPEG whose last scan is repeated ``repeats`` times: each copy is a pass over every
    pixel of the decode."""
    from PIL import Image

    buf = io.BytesIO()
    Image.new("RGB", (size, size), (90, 90, 90)).save(buf, format="JPEG", progressive=True)
    data = buf.getvalue()
    last = data.rfind(b"\xff\xda")
    return data[:last] + data[last:-2] * repeats + b"\xff\xd9"


def jpeg_base_colour_glb(jpeg: bytes) -> bytes:
    """A one-triangle GLB whose material's base colour is the image ``jpeg``."""
    doc, blob = triangle_doc()
    doc["buffers"][0]["byteLength"] = len(blob) + len(jpeg)
    doc["bufferViews"].append({"buffer": 0, "byteOffset": len(blob), "byteLength": len(jpeg)})
    doc["images"] = [{"bufferView": 2, "mimeType": "image/jpeg"}]
    doc["textures"] = [{"source": 0}]
    doc["materials"] = [{"pbrMetallicRoughness": {"baseColorTexture": {"index": 0}}}]
    doc["meshes"][0]["primitives"][0]["material"] = 0
    return glb_of(doc, blob + jpeg)


def textured_scene_glb(primitives: int, nodes: int, materials: int = 1) -> bytes:
    """One mesh of ``primitives`` triangles with TEXCOORD_0 (``materials`` base colours, in turn),
    placed by ``nodes`` nodes on a grid, so that no more than ``primitives`` layers cover a place."""
    doc, blob = triangle_doc()
    uv = np.array([[0, 0], [1, 0], [0, 1]], np.float32).tobytes()
    doc["bufferViews"].append({"buffer": 0, "byteOffset": len(blob), "byteLength": len(uv)})
    doc["accessors"].append({"bufferView": 2, "componentType": 5126, "count": 3, "type": "VEC2"})
    blob += uv
    doc["buffers"][0]["byteLength"] = len(blob)
    doc["materials"] = [
        {"name": f"m{i}", "pbrMetallicRoughness": {"baseColorFactor": [i / materials, 0.5, 0.5, 1]}}
        for i in range(materials)
    ]
    doc["meshes"][0]["primitives"] = [
        {"attributes": {"POSITION": 0, "TEXCOORD_0": 2}, "indices": 1, "material": k % materials}
        for k in range(primitives)
    ]
    side = max(1, int(np.ceil(np.sqrt(nodes))))
    doc["nodes"] = [
        {"mesh": 0, "translation": [float(i % side), float(i // side), 0.0]} for i in range(nodes)
    ]
    doc["scenes"] = [{"nodes": list(range(nodes))}]
    return glb_of(doc, blob)


def _zip(members: dict[str, bytes], *, symlink: str | None = None) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, data in members.items():
            zf.writestr(name, data)
        if symlink:
            info = zipfile.ZipInfo(symlink)
            info.external_attr = 0o120777 << 16
            zf.writestr(info, "/etc/passwd")
    return buf.getvalue()


VARIANTS = 15


def spread(per_category: int) -> list[int]:
    """``per_category`` of the variant numbers 0..14: the first, the last and evenly between."""
    if not 1 <= per_category <= VARIANTS:
        raise ValueError(f"per_category must be 1..{VARIANTS}, got {per_category}")
    if per_category == 1:
        return [0]
    return sorted({round(k * (VARIANTS - 1) / (per_category - 1)) for k in range(per_category)})


def _glb_instancing_bomb(i: int) -> tuple[str, bytes]:
    """A scene of 2000 instances of a mesh with ``100 + i`` primitives."""
    doc, blob = triangle_doc()
    doc["nodes"] = [{"children": list(range(1, 2001))}] + [{"mesh": 0}] * 2000
    doc["meshes"][0]["primitives"] = doc["meshes"][0]["primitives"] * (100 + i)
    return f"bomb{i}.glb", glb_of(doc, blob)


def _glb_node_cycle(i: int) -> tuple[str, bytes]:
    """Two nodes that are each other's child."""
    doc, blob = triangle_doc()
    doc["nodes"] = [{"children": [1]}, {"children": [0], "mesh": 0}]
    return f"cycle{i}.glb", glb_of(doc, blob)


def _glb_dangling_reference(i: int) -> tuple[str, bytes]:
    """A primitive whose POSITION names an accessor that does not exist."""
    doc, blob = triangle_doc()
    doc["meshes"][0]["primitives"][0]["attributes"]["POSITION"] = 5 + i
    return f"ref{i}.glb", glb_of(doc, blob)


def _gltf_bad_uri(i: int) -> tuple[str, bytes]:
    """A .gltf whose buffer points at a remote address, a local file or a broken data URI."""
    doc, _ = triangle_doc()
    doc["buffers"][0]["uri"] = [
        "http://169.254.169.254/x.bin",
        "file:///etc/passwd",
        "data:application/octet-stream;base64,@@@",
    ][i % 3]
    return f"uri{i}.gltf", json.dumps(doc).encode()


def _glb_bad_stride(i: int) -> tuple[str, bytes]:
    """A buffer view with a negative, zero, too small or huge byteStride."""
    # a negative or out-of-range stride once read before the buffer (SIGSEGV in the API)
    doc, blob = triangle_doc(count=2)
    doc["bufferViews"][0]["byteStride"] = [-65, -13, 0, 2, 253, 2**31, 6][i % 7] - 4 * (i // 7)
    return f"stride{i}.glb", glb_of(doc, blob)


def _glb_node_reuse(i: int) -> tuple[str, bytes]:
    """A chain of nodes each naming the next one twice: exponential if walked naively."""
    # node k has children [k+1, k+1]: 2^depth visits if walked
    depth = 20 + i
    doc, blob = triangle_doc(nodes=[{"children": [k + 1, k + 1]} for k in range(depth)] + [{"mesh": 0}])
    return f"reuse{i}.glb", glb_of(doc, blob)


def _glb_many_nodes(i: int) -> tuple[str, bytes]:
    """Tens of thousands of empty nodes."""
    # pygltflib takes about 0.75 ms per node to build its model: counted on the plain JSON first
    doc, blob = triangle_doc(nodes=[{"mesh": 0}] + [{}] * (20_000 + 1000 * i))
    return f"nodes{i}.glb", glb_of(doc, blob)


def _obj_many_slots(i: int) -> tuple[str, bytes]:
    """Thousands of ``usemtl`` slots of one triangle each: each slot once cost the bake a fit."""
    body = "".join(f"usemtl m{k}\nf 1 2 3\n" for k in range(4000 + 100 * i))
    return f"slots{i}.obj", (TRI.replace("f 1 2 3\n", "") + body).encode()


def _glb_many_materials(i: int) -> tuple[str, bytes]:
    """Thousands of materials (within the entries cap), one of them used."""
    doc, blob = triangle_doc(materials=[{"name": f"m{k}"} for k in range(2000 + 100 * i)])
    doc["meshes"][0]["primitives"][0]["material"] = i
    return f"materials{i}.glb", glb_of(doc, blob)


def _gltf_side_file(i: int) -> tuple[str, bytes]:
    """A lone .gltf naming a file that might lie beside the upload (another upload, a secret)."""
    doc, _ = triangle_doc()
    doc["buffers"][0]["uri"] = ["secret.bin", "upload.bin", "./meshtex-upload.obj", "data.bin"][i % 4]
    return f"side{i}.gltf", json.dumps(doc).encode()


PLY_TEXTURE_BOMB: list[bytes] = []  # one 9000² PNG (about 80 kB), made once


def _ply_texture_bomb(i: int) -> tuple[str, bytes]:
    """A zipped PLY whose ``comment TextureFile`` is a 9000² PNG, over the pixel cap."""
    if not PLY_TEXTURE_BOMB:
        from PIL import Image

        buf = io.BytesIO()
        Image.new("L", (9000, 9000)).save(buf, format="PNG", compress_level=9)
        PLY_TEXTURE_BOMB.append(buf.getvalue())
    ply = (
        "ply\nformat ascii 1.0\ncomment TextureFile tex.png\nelement vertex 3\nproperty float x\n"
        "property float y\nproperty float z\nproperty float texture_u\nproperty float texture_v\n"
        "element face 1\nproperty list uchar int vertex_indices\nend_header\n"
        f"0 0 0 0 0\n1 0 0 1 0\n0 1 0 0 {1 - i / 100}\n3 0 1 2\n"
    )
    return f"plytex{i}.zip", _zip({"m.ply": ply.encode(), "tex.png": PLY_TEXTURE_BOMB[0]})


def _glb_stacked_primitives(i: int) -> tuple[str, bytes]:
    """One mesh of ``500 + i`` primitives over the same triangle, placed twice (the issue's file had
    10,000: the per-primitive scene passes ran for minutes); now its layers are counted at upload."""
    doc, blob = triangle_doc()
    doc["meshes"][0]["primitives"] = doc["meshes"][0]["primitives"] * (500 + i)
    doc["nodes"] = [{"mesh": 0}, {"mesh": 0}]
    doc["scenes"] = [{"nodes": [0, 1]}]
    return f"prims{i}.glb", glb_of(doc, blob)


def _zip_declared_bomb(i: int) -> tuple[str, bytes]:
    """A zip whose central directory declares a 2 GiB member."""
    # a member whose central-directory entry declares 2^31 + i bytes unpacked: refused unread
    data = bytearray(_zip({"m.obj": TRI.encode()}))
    central = data.rindex(b"PK\x01\x02")
    struct.pack_into("<I", data, central + 24, 2**31 + i)
    return f"declared{i}.zip", bytes(data)


def categories(rng: random.Random, per_category: int = VARIANTS) -> dict[str, list[tuple[str, bytes]]]:
    """{category: [(file name, bytes)] * per_category}."""
    out: dict[str, list[tuple[str, bytes]]] = {}
    variants = spread(per_category)

    def add(name: str, make) -> None:
        out[name] = [make(i) for i in variants]

    add("empty", lambda i: (f"empty{i}.obj", b""))
    add("noise", lambda i: (f"noise{i}.glb", rng.randbytes(64 + 97 * i)))
    add("glb_truncated", lambda i: (f"cut{i}.glb", glb_of(*triangle_doc())[: 12 + 3 * i]))
    add("glb_bad_json", lambda i: (f"json{i}.glb", glb_of({}, json_bytes=b"{" + rng.randbytes(10 + i))))
    add(
        "glb_chunk_overflow",
        lambda i: (
            f"over{i}.glb",
            struct.pack("<4sII", b"glTF", 2, 40) + struct.pack("<II", 2**31 - i, 0x4E4F534A) + b"{}  ",
        ),
    )
    add("glb_index_past_vertices", lambda i: (f"idx{i}.glb", glb_of(*triangle_doc(count=1 + i % 2))))
    add(
        "glb_accessor_count_huge",
        lambda i: (f"huge{i}.glb", glb_of(*triangle_doc(count=10**9 + i, index_count=3))),
    )
    add(
        "glb_required_draco",
        lambda i: (
            f"draco{i}.glb",
            glb_of(
                *triangle_doc(
                    extensionsUsed=["KHR_draco_mesh_compression"],
                    extensionsRequired=["KHR_draco_mesh_compression"],
                )
            ),
        ),
    )
    add("glb_instancing_bomb", _glb_instancing_bomb)
    add("glb_node_cycle", _glb_node_cycle)
    add("glb_dangling_reference", _glb_dangling_reference)
    add("obj_two_coordinates", lambda i: (f"flat{i}.obj", ("v 0 0\n" * (3 + i) + "f 1 2 3\n").encode()))
    add("obj_index_out_of_range", lambda i: (f"far{i}.obj", (TRI + f"f 1 2 {99 + i}\n").encode()))
    add(
        "obj_nan_vertices",
        lambda i: (f"nan{i}.obj", ("v nan 0 0\nv inf 1 0\nv 0 -inf 0\nf 1 2 3\n" * (i + 1)).encode()),
    )
    add("obj_no_faces", lambda i: (f"points{i}.obj", ("v 0 0 0\n" * (i + 1)).encode()))
    add("obj_binary_garbage", lambda i: (f"garbage{i}.obj", b"v " + rng.randbytes(2000 + i) + b"\nf 1 2 3\n"))
    add("zip_bomb", lambda i: (f"bomb{i}.zip", _zip({"m.obj": TRI.encode() + b"#" * (2**20 * (20 + i))})))
    add("zip_nested", lambda i: (f"nested{i}.zip", _zip({"inner.zip": _zip({"m.obj": TRI.encode()})})))
    add("zip_traversal", lambda i: (f"trav{i}.zip", _zip({"../" * (i + 1) + "m.obj": TRI.encode()})))
    add("zip_symlink", lambda i: (f"link{i}.zip", _zip({"m.obj": TRI.encode()}, symlink=f"tex{i}.png")))
    add("gltf_bad_uri", _gltf_bad_uri)
    add("glb_bad_stride", _glb_bad_stride)
    add("glb_node_reuse", _glb_node_reuse)
    add("glb_many_nodes", _glb_many_nodes)
    # 510k one-line faces deflate to a few KB: counted in the bytes before any parse
    flood = TRI.encode() + b"f 1 2 3\n" * 510_000
    add("obj_face_flood", lambda i: (f"flood{i}.zip", _zip({"m.obj": flood + b"#" * i})))
    add("zip_declared_bomb", _zip_declared_bomb)
    add("obj_many_slots", _obj_many_slots)
    add("glb_many_materials", _glb_many_materials)
    add("gltf_side_file", _gltf_side_file)
    add("ply_texture_bomb", _ply_texture_bomb)
    add("glb_stacked_primitives", _glb_stacked_primitives)
    # copies of one triangle whose UVs cover the whole square: 713 bytes once froze a dev API for
    # minutes (every copy drawn over every texel and every view pixel)
    stacked = "v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 0 1\n"
    add(
        "obj_stacked_faces",
        lambda i: (
            f"stack{i}.zip",
            _zip({"m.obj": (stacked + "f 1/1 2/2 3/3\n" * (20_000 + 1000 * i)).encode()}),
        ),
    )
    return out


def write(folder: Path, seed: int = 0, per_category: int = VARIANTS) -> list[tuple[str, Path]]:
    """Write the corpus into ``folder``: [(category, path)]."""
    folder.mkdir(parents=True, exist_ok=True)
    rng = random.Random(seed)
    files = []
    for category, items in categories(rng, per_category).items():
        for name, data in items:
            path = folder / f"{category}__{name}"
            path.write_bytes(data)
            files.append((category, path))
    return files


if __name__ == "__main__":
    files = write(Path(sys.argv[1]), per_category=int(sys.argv[2]) if len(sys.argv) > 2 else VARIANTS)
    counts: dict[str, int] = {}
    for category, _ in files:
        counts[category] = counts.get(category, 0) + 1
    for category, n in counts.items():
        print(f"{category}: {n}")
    print(f"{len(files)} files in {len(counts)} categories")
