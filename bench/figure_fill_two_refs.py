"""Where the fill may paint: the oracle with two references, the main views painting reference A (the
procedural texture) and the fill views painting B (flat orange), on a torus with 4 views. A fill that
paints only what was missed turns the holes orange and leaves the rest as the job without a fill made
it; one that repaints shows orange (and changed texels) far from any hole.

Writes a PNG (rows: four cameras; columns: the job without the fill, the job with it, and in red the
texels the fill changed by more than 2/255) and prints, by distance from the nearest hole in the fill
plan's grid cells, the share of the main views' texels the fill changed by more than 2/255, and the
largest change beyond 4 cells.

``.venv/bin/python bench/figure_fill_two_refs.py --out docs/fill_two_refs.png`` (run it in another
checkout with ``PYTHONPATH=<that checkout>`` to draw the same figure for its code)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import _common
import torch
import torch.nn.functional as F


def near(cells: torch.Tensor, size: int, radius: int) -> torch.Tensor:
    """(G*G,) bool: the cells within ``radius`` cells (Chebyshev) of a True cell."""
    grid = cells.reshape(1, 1, size, size).float()
    return (F.max_pool2d(grid, 2 * radius + 1, 1, radius) > 0).reshape(-1)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=_common.ROOT / "docs" / "fill_two_refs.png")
    args = ap.parse_args()

    from engine.backends.oracle import OracleBackend
    from engine.geometry.cameras import make_cameras
    from engine.geometry.raster import GLContext, rasterize, rasterize_uv
    from engine.geometry.render import grid, render_textured
    from engine.io.png import png_bytes
    from engine.io.samples import two_reference_torus
    from engine.params import TextureParams
    from engine.pipeline.context import JobContext
    from engine.pipeline.fill_plan import (
        candidate_cameras,
        grid_size,
        measure_visibility,
        seen_by,
        texel_weights,
    )
    from engine.pipeline.texture import texture_mesh

    glctx = GLContext.create()
    a, b = two_reference_torus()
    base = dict(prompt="oracle", views=4, steps=8, resolution=192, texture_size=512, invert_steps=2)
    base.update(invert_texture_size=192, fill_candidates=32)
    alone = texture_mesh(
        a, JobContext(OracleBackend(a, later_reference=b), glctx, TextureParams(**base, fill_views=0))
    )
    filled = texture_mesh(
        a, JobContext(OracleBackend(a, later_reference=b), glctx, TextureParams(**base, fill_views="auto"))
    )

    target, t, size = filled.mesh, 512, grid_size(512, 192)
    main_buf = rasterize(glctx, target.normalized_vertices(), target.faces, filled.cameras, 192, uv=target.uv)
    seen = seen_by(texel_weights(main_buf, size, 1.0))
    visible = measure_visibility(glctx, target, candidate_cameras(32, filled.cameras), 192, size, 1.0).visible
    holes = visible & ~seen
    cells = torch.arange(t) * size // t
    cell_of = (cells[:, None] * size + cells[None, :]).reshape(-1)
    charts = rasterize_uv(glctx, target.uv, target.faces, t).mask
    diff = (filled.texture - alone.texture).abs().amax(0)
    changed = diff > 2 / 255
    bands, last = {}, torch.zeros(size * size, dtype=torch.bool)
    for lo, hi in ((0, 2), (2, 4), (4, 8), (8, 16), (16, 32), (32, 10_000)):
        ring = seen & near(holes, size, hi) & ~(near(holes, size, lo) if lo else last)
        texels = ring[cell_of].reshape(t, t) & charts
        bands[f"{lo}-{hi}" if hi < 10_000 else f">{lo}"] = round(float(changed[texels].float().mean()), 4)
    far = (seen & ~near(holes, size, 4))[cell_of].reshape(t, t) & charts
    figures = {
        "fill_views": len(filled.fill_cameras),
        "changed_share_by_cells_from_a_hole": bands,
        "max_change_beyond_4_cells": round(float(diff[far].max()), 4),
    }
    print(json.dumps(figures))

    cams = make_cameras(layout="list", angles=[(0.0, 35.0), (90.0, -35.0), (180.0, 10.0), (270.0, -60.0)])
    red = torch.zeros_like(filled.texture)
    red[0] = changed.float()
    rows = []
    for cam in cams:
        for tex in (alone.texture, filled.texture, red):
            rows.append(render_textured(glctx, target, [cam], 256, texture=tex)[0])
    args.out.write_bytes(png_bytes(grid(torch.stack(rows), columns=3)))
    print(args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
