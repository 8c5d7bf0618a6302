"""Child process for xatlas (it can segfault on some inputs): ``python -m engine.geometry.xatlas_child
IN OUT``.

IN is an .npz with ``vertices`` (V, 3) float32, ``faces`` (F, 3) uint32 and ``resolution`` (); OUT gets
``vmapping`` (V',), ``indices`` (F, 3), ``uvs`` (V', 2) and ``charts`` (). With ``part_faces`` (P + 1,)
and ``part_vertices`` (P + 1,) offsets in IN, each part (its faces index its own vertices) is added as
its own mesh: xatlas charts the parts on its worker threads at once and packs them into one atlas; OUT
then holds the parts' results one after another, with ``out_vertices`` (P + 1,) offsets. Imports only
numpy and xatlas.
"""

from __future__ import annotations

import sys

import numpy as np


def main(argv: list[str]) -> int:
    import xatlas

    src, dst = argv
    data = np.load(src)
    atlas = xatlas.Atlas()
    if "part_faces" in data:
        pf, pv = data["part_faces"], data["part_vertices"]
        vertices, faces = data["vertices"], data["faces"]  # an npz member decodes on every access
        for i in range(len(pf) - 1):
            atlas.add_mesh(vertices[pv[i] : pv[i + 1]], faces[pf[i] : pf[i + 1]])
    else:
        pf = None
        atlas.add_mesh(data["vertices"], data["faces"])
    pack = xatlas.PackOptions()
    resolution = int(data["resolution"])
    if resolution > 0:
        pack.resolution = resolution
        pack.padding = max(2, resolution // 256)
        pack.bilinear = True
    atlas.generate(xatlas.ChartOptions(), pack)
    if pf is None:
        vmapping, indices, uvs = atlas[0]
        np.savez(dst, vmapping=vmapping, indices=indices, uvs=uvs, charts=atlas.chart_count)
        return 0
    if atlas.atlas_count != 1:
        print(f"xatlas packed the parts into {atlas.atlas_count} atlases", file=sys.stderr)
        return 3
    out = [atlas[i] for i in range(len(pf) - 1)]
    offsets = np.concatenate([[0], np.cumsum([len(vm) for vm, _, _ in out])])
    np.savez(
        dst,
        out_faces=np.concatenate([[0], np.cumsum([len(ix) for _, ix, _ in out])]),
        vmapping=np.concatenate([vm for vm, _, _ in out]),
        indices=np.concatenate([ix for _, ix, _ in out]),
        uvs=np.concatenate([uv for _, _, uv in out]),
        out_vertices=offsets,
        charts=atlas.chart_count,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
