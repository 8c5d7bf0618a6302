"""Concept art for named views, drawn: the oracle paints texture B on the cup, the references are renders
of texture A from the front and the left, so what came back from the art and what the prompt's views
painted are told apart. One row per reference: the reference as sent, the result rendered from the
reference's view, and from behind it (where no reference was given: the prompt's views and B).

Prints each reference's fit (the manifest's ``references``) and the share of texels that came from the
references.

``.venv/bin/python bench/figure_references.py --out docs/references.png``"""

from __future__ import annotations

import argparse
import io
import json
from dataclasses import replace
from pathlib import Path

import _common
import numpy as np
import torch


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=_common.ROOT / "docs" / "references.png")
    ap.add_argument("--size", type=int, default=256, help="the figure's tiles and the job's resolution")
    args = ap.parse_args()

    from PIL import Image

    from engine.backends.oracle import OracleBackend
    from engine.geometry.cameras import make_cameras
    from engine.geometry.raster import GLContext
    from engine.geometry.render import grid, render_textured
    from engine.io.png import png_bytes
    from engine.io.samples import concept_art, cup, procedural_texture
    from engine.meshdata import Material
    from engine.params import TextureParams
    from engine.pipeline.context import JobContext
    from engine.pipeline.references import read_references
    from engine.pipeline.texture import texture_mesh

    glctx = GLContext.create()
    base = cup(segments=48)
    a, b = (
        replace(base, materials=(Material("paint", image=procedural_texture(512, seed=s)),)) for s in (0, 7)
    )
    views = {"front": (0.0, 0.0), "left": (-90.0, 0.0)}
    images = {f"{v}.png": concept_art(glctx, a, angles, args.size) for v, angles in views.items()}
    params = TextureParams(
        prompt="a cup", views=4, steps=10, resolution=args.size, texture_size=1024, invert=False, uv="keep",
        fill_views=0, references=[f"{v}={v}.png" for v in views],
    )  # fmt: skip
    refs = read_references(params.references, images, 2**26)
    result = texture_mesh(base, JobContext(OracleBackend(b), glctx, params), references=refs)
    print(json.dumps({"references": result.metrics["references"], "looks": result.metrics.get("looks")}))

    tiles = []
    for view, (az, el) in views.items():
        art = Image.open(io.BytesIO(images[f"{view}.png"])).convert("RGBA")
        white = Image.new("RGBA", art.size, (255, 255, 255, 255))
        sent = np.asarray(Image.alpha_composite(white, art).convert("RGB"), dtype=np.float32) / 255.0
        tiles.append(torch.from_numpy(sent).permute(2, 0, 1))
        cams = make_cameras(layout="list", angles=[(az, el), (az + 180.0, el)])
        tiles.extend(render_textured(glctx, result.mesh, cams, args.size, texture=result.texture, lit=False))
    args.out.write_bytes(png_bytes(grid(torch.stack(tiles), columns=3)))
    print(args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
