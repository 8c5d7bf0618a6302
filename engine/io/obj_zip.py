"""model.zip, the one OBJ writer: ``model.obj``, one MTL per look and every texture file, named as in
every other format (:func:`engine.io.result.texture_files`); 1-based OBJ indices, v up UVs.

An OBJ input keeps its objects, groups and material slots, and the MTL each slot's other maps (copied
into the zip) and values; its slots textured in their own UVs name their own files. Any other input is
flattened (:mod:`engine.io.obj_flat`): one object, the job's textures on its UVs. A job with variants
writes ``model_<look>.mtl`` per look beside ``model.mtl`` (the first look's): a viewer switches looks
by loading another MTL.
"""

from __future__ import annotations

import io
import zipfile

import numpy as np

from engine.io.channels import BASE_COLOR, channel
from engine.io.obj_flat import flat_mtl, flat_obj
from engine.io.png import texture_png
from engine.io.result import JOB_UV, KEPT, TextureResult, object_name, texture_files


def obj_zip_bytes(result: TextureResult, *, stem: str = "model") -> bytes:
    """The zip of ``result`` (see the module's docstring)."""
    mesh, keep = result.mesh, result.kept()
    layout = mesh.obj if mesh.scene is None else None
    own_slots = result.kind == "slots"
    geo = result.source if own_slots else mesh
    if not own_slots and (mesh.uv is None or not np.isfinite(mesh.uv).all()):
        raise ValueError("mesh must have complete UVs to export a textured OBJ")
    files = texture_files(result)
    images: dict[str, object] = {}
    mtls: dict[str, str] = {}
    for j, look in enumerate(result.looks):
        surfaces = sorted(look.slots()) if own_slots else [JOB_UV]
        maps = {}  # the look's {surface: {map statement: file}}
        for surface in surfaces:
            maps[surface] = {}
            for name, texture in look.textures[surface].items():
                file = files[(j, surface, name)]
                maps[surface][channel(name).mtl] = file
                images[file] = texture
        if layout is None:
            own_files = {slot: files.get((KEPT, slot, BASE_COLOR)) for slot in keep}
            text, own = flat_mtl(mesh, maps[JOB_UV], kept=own_files)
            images.update(own)
        else:
            from engine.io.obj import mtl_text

            slots = (
                maps
                if own_slots
                else dict.fromkeys((s for s in range(len(mesh.materials)) if s not in keep), maps[JOB_UV])
            )
            text = mtl_text(geo, layout, slots)
        if j == 0:
            mtls[f"{stem}.mtl"] = text
        if result.named_looks:
            mtls[f"{stem}_{look.name}.mtl"] = text
    if layout is None:
        obj = flat_obj(mesh, stem, object_name(mesh), keep=keep, source=result.source if keep else None)
    else:
        from engine.io.obj import obj_text

        obj = obj_text(geo, layout, mtllib=f"{stem}.mtl")
    extra = {} if layout is None else kept_files(result, layout, set(images), own_slots)
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        zf.writestr(f"{stem}.obj", obj)
        for name, text in mtls.items():
            zf.writestr(name, text)
        for name, image in images.items():  # a PNG is compressed already
            zf.writestr(name, texture_png(image), compress_type=zipfile.ZIP_STORED)
        for name, data in extra.items():
            zf.writestr(name, data)
    return buf.getvalue()


def kept_files(result: TextureResult, layout, written: set[str], own_slots: bool) -> dict[str, bytes]:
    """The OBJ input's files that go with its MTL: its other maps, and a slot's own ``map_Kd`` where
    no look textures that slot (a ``materials`` selection's others)."""
    from engine.io.obj import map_file

    mesh, keep = result.mesh, result.kept()
    textured = result.looks[0].slots() if own_slots else None
    files = {n: d for n, d in layout.files.items() if n not in written}
    for slot in range(len(mesh.materials)):
        if (slot in textured) if own_slots else (slot not in keep):
            continue
        for line in layout.mtl.get(mesh.materials[slot].name, []):
            ref = map_file(line)
            if ref in layout.kd_files and ref not in written:
                files[ref] = layout.kd_files[ref]
    return files
