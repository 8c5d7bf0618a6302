"""Child process for xatlas (it can segfault on some inputs): ``python -m engine._xatlas_child IN OUT``.

IN is an .npz with ``vertices`` (V, 3) float32, ``faces`` (F, 3) uint32 and ``resolution`` (); OUT gets
``vmapping`` (V',), ``indices`` (F, 3), ``uvs`` (V', 2) and ``charts`` (). Imports only numpy and xatlas.
"""

from __future__ import annotations

import sys

import numpy as np


def main(argv: list[str]) -> int:
    import xatlas

    src, dst = argv
    data = np.load(src)
    atlas = xatlas.Atlas()
    atlas.add_mesh(data["vertices"], data["faces"])
    pack = xatlas.PackOptions()
    resolution = int(data["resolution"])
    if resolution > 0:
        pack.resolution = resolution
        pack.padding = max(2, resolution // 256)
        pack.bilinear = True
    atlas.generate(xatlas.ChartOptions(), pack)
    vmapping, indices, uvs = atlas[0]
    np.savez(dst, vmapping=vmapping, indices=indices, uvs=uvs, charts=atlas.chart_count)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
