"""A .gltf (JSON with its buffers and images as data URIs or as files beside it in a bundle) packed
into the equivalent binary glTF, so that it is read, textured and written back exactly as a .glb is.

Every buffer becomes one part of the single binary buffer (4-byte aligned, its views re-pointed), every
image with a URI becomes a buffer view; nothing else in the document changes.
"""

from __future__ import annotations

import base64
import binascii
import json
import struct
from urllib.parse import unquote

from engine.errors import MeshError

IMAGE_TYPES = {".png": "image/png", ".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".webp": "image/webp"}


def _fetch(uri: str, resolver, what: str) -> tuple[bytes, str | None]:
    """(bytes, mime type of a data URI or None) of a buffer's or image's URI."""
    if uri.startswith("data:"):
        head, _, payload = uri.partition(",")
        mime = head[5:].split(";")[0] or None
        try:
            data = (
                base64.b64decode(payload, validate=True) if ";base64" in head else unquote(payload).encode()
            )
        except (binascii.Error, ValueError) as exc:
            raise MeshError(f"the glTF's {what} has a malformed data URI", code="parse_error") from exc
        return data, mime
    if "://" in uri:
        raise MeshError(
            f"the glTF's {what} refers to {uri[:80]!r}; only files in the upload are read", code="parse_error"
        )
    try:
        return resolver.get(unquote(uri)), None
    except (FileNotFoundError, IsADirectoryError, KeyError) as exc:
        raise MeshError(
            f"the glTF's {what} refers to {uri[:80]!r}, which is not in the upload; upload a .glb, or a "
            ".zip bundle of the .gltf with its files",
            code="parse_error",
        ) from exc


def json_object(text: bytes, what: str) -> dict:
    """The JSON object in ``text``, or a ``parse_error`` naming ``what`` ("gltf file", "glb file")."""
    try:
        doc = json.loads(text)
    except (ValueError, UnicodeDecodeError) as exc:
        raise MeshError(f"the {what} cannot be parsed: {exc}", code="parse_error") from exc
    if not isinstance(doc, dict):
        raise MeshError(f"the {what} is not a JSON object", code="parse_error")
    return doc


def gltf_as_glb(text: bytes, resolver) -> bytes:
    """The binary glTF equivalent of a .gltf document (its files read through ``resolver``)."""
    doc = json_object(text, "gltf file")
    blob = bytearray()
    base = []
    for i, buffer in enumerate(doc.get("buffers") or []):
        blob.extend(b"\x00" * (-len(blob) % 4))
        base.append(len(blob))
        uri = buffer.get("uri")
        if uri is None:
            raise MeshError(f"buffer {i} of the .gltf has no uri", code="parse_error")
        data, _ = _fetch(str(uri), resolver, f"buffer {i}")
        length = int(buffer.get("byteLength", len(data)))
        if len(data) < length:
            raise MeshError(
                f"buffer {i} holds {len(data)} bytes, fewer than its byteLength {length}", code="parse_error"
            )
        blob.extend(data[:length])
    for view in doc.get("bufferViews") or []:
        index = int(view.get("buffer", 0))
        if not 0 <= index < len(base):
            raise MeshError(
                f"a buffer view refers to buffer {index}, which the file does not have", code="parse_error"
            )
        view["buffer"] = 0
        view["byteOffset"] = int(view.get("byteOffset", 0)) + base[index]
    for i, image in enumerate(doc.get("images") or []):
        uri = image.pop("uri", None)
        if uri is None:
            continue
        data, mime = _fetch(str(uri), resolver, f"image {i}")
        suffix = "." + str(uri).rsplit(".", 1)[-1].lower() if "." in str(uri)[-6:] else ""
        blob.extend(b"\x00" * (-len(blob) % 4))
        doc.setdefault("bufferViews", []).append(
            {"buffer": 0, "byteOffset": len(blob), "byteLength": len(data)}
        )
        blob.extend(data)
        image["bufferView"] = len(doc["bufferViews"]) - 1
        image["mimeType"] = image.get("mimeType") or mime or IMAGE_TYPES.get(suffix, "image/png")
    blob.extend(b"\x00" * (-len(blob) % 4))
    doc["buffers"] = [{"byteLength": len(blob)}] if blob or doc.get("buffers") else []
    body = json.dumps(doc, separators=(",", ":")).encode("utf-8")
    body += b" " * (-len(body) % 4)
    chunks = [struct.pack("<II", len(body), 0x4E4F534A), body]
    if blob:
        chunks += [struct.pack("<II", len(blob), 0x004E4942), bytes(blob)]
    total = 12 + sum(len(c) for c in chunks)
    return struct.pack("<4sII", b"glTF", 2, total) + b"".join(chunks)
