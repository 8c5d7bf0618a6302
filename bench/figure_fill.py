"""The figure of the fill views: the milk truck and the ogre from below, with the oracle backend (the right
answer known), at the ``standard`` preset's views without the fill (``fill_views=0``) and with it (its
default), beside the reference. The ogre has no texture of its own: it is unwrapped and given the
procedural test texture under a fine checker (``bench_fill.detailed_texture``), which then is its
reference. Steps are cut to 10 and the inversion to 5 (the
oracle converges in a few steps; the views and the fill are the standard ones).

Writes ``docs/fill_below.png`` (rows: truck from below, truck from below-front, ogre from below, ogre from
below-front; columns: reference, without fill, with fill) and prints the agreement of each job over the
whole sphere. ``.venv/bin/python bench/figure_fill.py [--out docs/fill_below.png]``
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import _common
import numpy as np
import torch
from bench_fill import detailed_texture

SHARED = Path(__file__).resolve().parent.parent.parent / "shared" / "meshes"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=_common.ROOT / "docs" / "fill_below.png")
    ap.add_argument("--resolution", type=int, default=320)
    args = ap.parse_args()

    from engine.backends.oracle import OracleBackend
    from engine.geometry.cameras import camera_from_direction
    from engine.geometry.raster import GLContext
    from engine.geometry.render import grid, render_textured
    from engine.geometry.uv import prepare_uv
    from engine.io.mesh import load_mesh
    from engine.io.png import png_bytes
    from engine.params import TextureParams
    from engine.pipeline.context import JobContext
    from engine.pipeline.fill_plan import surface_agreement
    from engine.pipeline.texture import texture_mesh

    glctx = GLContext.create()
    truck = load_mesh(SHARED / "milk_truck" / "CesiumMilkTruck.glb")
    ogre, _ = prepare_uv(load_mesh(SHARED / "ogre" / "ogre.obj"), "unwrap", glctx, texture_size=1024)
    ogre = ogre.with_texture(detailed_texture(1024))
    below = [camera_from_direction((0.0, -1.0, 0.0)), camera_from_direction((0.35, -0.75, 0.55))]
    tiles, figures = [], {}
    for name, mesh in (("truck", truck), ("ogre", ogre)):
        results = {}
        for label, fill in (("without fill", 0), ("with fill", "auto")):
            params = TextureParams(prompt="oracle", steps=10, invert_steps=5, fill_views=fill)
            result = texture_mesh(mesh, JobContext(OracleBackend(mesh), glctx, params))
            results[label] = result
            figures[f"{name}, {label}"] = {
                "agreement": round(surface_agreement(glctx, result.mesh, result.texture, mesh), 4),
                "visible_coverage": result.metrics["visible_coverage"],
                "visible_coverage_after_fill": result.metrics["visible_coverage_after_fill"],
                "fill_views": len(result.fill_cameras),
            }
            print(name, label, json.dumps(figures[f"{name}, {label}"]), flush=True)
        ref = render_textured(glctx, mesh, below, args.resolution, lit=False)
        rows = [ref]
        for label in ("without fill", "with fill"):
            r = results[label]
            rows.append(render_textured(glctx, r.mesh, below, args.resolution, texture=r.texture, lit=False))
        for i in range(len(below)):
            tiles += [rows[0][i], rows[1][i], rows[2][i]]
    args.out.write_bytes(png_bytes(grid(torch.stack(tiles), columns=3)))
    print(json.dumps({"out": str(args.out), "figures": figures}, indent=2))
    return 0


if __name__ == "__main__":
    np.seterr(all="ignore")
    sys.exit(main())
