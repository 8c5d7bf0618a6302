"""Schemathesis hooks for the contract run (``SCHEMATHESIS_HOOKS=service.testing.contract.hooks``).

JSON Schema cannot say what a mesh file holds, so the spec names the media types of the ``file`` and
``mask`` parts and these strategies draw real files of each: small random meshes (a jittered grid,
its size and placement drawn) as OBJ, a zipped OBJ, GLB, glTF, STL, PLY and OFF, and PNG or JPEG masks.
Webhook URLs are drawn on literal public addresses, so that no test resolves a name.
"""

from __future__ import annotations

import io
import ipaddress
import json
import zipfile

import numpy as np
import schemathesis
import trimesh
from hypothesis import strategies as st
from PIL import Image


@st.composite
def meshes(draw) -> trimesh.Trimesh:
    """A height-field grid of n x m quads (2 n m faces), jittered, scaled and moved."""
    n, m = draw(st.integers(1, 6)), draw(st.integers(1, 6))
    seed = draw(st.integers(0, 2**32 - 1))
    scale = draw(st.floats(0.01, 100.0))
    offset = np.array(draw(st.tuples(*[st.floats(-100.0, 100.0)] * 3)))
    rng = np.random.default_rng(seed)
    u, v = np.meshgrid(np.linspace(0, 1, n + 1), np.linspace(0, 1, m + 1), indexing="ij")
    height = rng.uniform(0, 0.3, u.shape)
    verts = np.stack([u, v, height], -1).reshape(-1, 3) * scale + offset
    faces = []
    for i in range(n):
        for j in range(m):
            a, b = i * (m + 1) + j, (i + 1) * (m + 1) + j
            c, d = b + 1, a + 1
            faces += [(a, b, c), (a, c, d)]
    return trimesh.Trimesh(verts, np.array(faces), process=False)


def _obj(mesh: trimesh.Trimesh) -> bytes:
    lines = [f"v {x:.6g} {y:.6g} {z:.6g}" for x, y, z in mesh.vertices]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in mesh.faces]
    return ("\n".join(lines) + "\n").encode()


def _zip(mesh: trimesh.Trimesh) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        zf.writestr("model.obj", _obj(mesh))
    return buf.getvalue()


def _gltf(mesh: trimesh.Trimesh) -> bytes:
    files = trimesh.exchange.gltf.export_gltf(trimesh.Scene(mesh), embed_buffers=True)
    return files["model.gltf"]


def _off(mesh: trimesh.Trimesh) -> bytes:
    head = f"OFF\n{len(mesh.vertices)} {len(mesh.faces)} 0\n"
    body = "".join(f"{x:.6g} {y:.6g} {z:.6g}\n" for x, y, z in mesh.vertices)
    body += "".join(f"3 {a} {b} {c}\n" for a, b, c in mesh.faces)
    return (head + body).encode()


WRITERS = {
    "model/obj": _obj,
    "application/zip": _zip,
    "model/gltf-binary": lambda m: m.export(file_type="glb"),
    "model/gltf+json": _gltf,
    "model/stl": lambda m: m.export(file_type="stl"),
    "model/x-ply": lambda m: m.export(file_type="ply"),
    "model/x-off": _off,
}
for media_type, write in WRITERS.items():
    schemathesis.openapi.media_type(media_type, meshes().map(write))


@st.composite
def masks(draw, fmt: str) -> bytes:
    w, h = draw(st.integers(8, 96)), draw(st.integers(8, 96))
    seed = draw(st.integers(0, 2**32 - 1))
    pixels = (np.random.default_rng(seed).random((h, w)) > 0.5).astype(np.uint8) * 255
    buf = io.BytesIO()
    Image.fromarray(pixels, "L").save(buf, format=fmt)
    return buf.getvalue()


schemathesis.openapi.media_type("image/png", masks("PNG"))
schemathesis.openapi.media_type("image/jpeg", masks("JPEG"))

public_v4 = st.ip_addresses(v=4).filter(lambda a: a.is_global and not a.is_multicast)
paths = st.text("abcdefghijklmnopqrstuvwxyz0123456789-_/", max_size=40)
webhook_urls = st.builds(lambda ip, path: f"https://{ipaddress.ip_address(ip)}/{path}", public_v4, paths)
schemathesis.openapi.format("uri", webhook_urls)


# Answers the spec documents for a request it allows: 413 and 415 for file parts that are not a mesh or
# too big (schemathesis also draws arbitrary bytes for them), and 422 idempotency_key_reused when a
# drawn Idempotency-Key comes back with another payload (the IETF draft's answer).
# A materials selection can only be checked against the file, MESHTEX_MAX_VARIANTS may be below the
# schema's bound, and variant names are distinct regardless of case: their 422s are documented too.
FILE_DEPENDENT = {
    "idempotency_key_reused",
    "unknown_material",
    "empty_selection",
    "too_many_variants",
    "duplicate_variant_names",  # case-insensitive: no JSON schema keyword says it
    # reference parts are matched to params.references by their file names, and read as images
    "reference_missing",
    "reference_unnamed",
    "reference_duplicate",
    "reference_unreadable",
    "reference_empty",
}
DOCUMENTED = {
    ("POST", "/v1/jobs"): {413: None, 415: None, 422: FILE_DEPENDENT},
    ("POST", "/v1/inspect"): {413: None, 415: None},  # arbitrary bytes for the file part too
}
ACCEPTED = {200, 201, 202, 204, 206, 304, 307, 401, 403, 404, 409, 429}


@schemathesis.check
def spec_allowed_is_accepted(ctx, response, case) -> bool | None:
    """A request drawn as valid gets a success, a not-found or a documented refusal: never another 4xx."""
    meta = case.meta
    if meta is None or not meta.generation.mode.is_positive or response.status_code >= 500:
        return None  # not_a_server_error owns 5xx
    if response.status_code in ACCEPTED:
        return None
    body = getattr(case.body, "body", case.body)
    if isinstance(body, dict) and {"file", "mask"} <= body.keys():
        return None  # the spec's oneOf forbids both parts; the coverage phase draws them as valid anyway
    allowed = DOCUMENTED.get((case.method.upper(), case.operation.path), {})
    if response.status_code == 422 and _model_rules_only(response):
        return None
    if response.status_code in allowed:
        code = allowed[response.status_code]
        if code is None or _code(response) in code:
            return None
    raise AssertionError(
        f"{case.method} {case.formatted_path}: a request the spec allows was refused with "
        f"{response.status_code} {_code(response)}"
    )


# the rules a backend keeps beyond the schema (a scheduler it cannot run, a resolution that is not a
# multiple of its own; engine/registry.py: check_backend): 422 invalid_params, every error of this type
MODEL_RULE = "unsupported_by_model"


def _model_rules_only(response) -> bool:
    try:
        problem = json.loads(response.content)
    except (ValueError, AttributeError):
        return False
    errors = problem.get("errors") or []
    return (
        problem.get("code") == "invalid_params"
        and bool(errors)
        and all(e.get("type") == MODEL_RULE for e in errors)
    )


def _code(response) -> str | None:
    try:
        return json.loads(response.content).get("code")
    except (ValueError, AttributeError):
        return None
