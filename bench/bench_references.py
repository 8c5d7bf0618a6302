"""What concept art costs a job (issue 34): reading, keying and aligning one reference at the sizes users
send, up to the API's limit (4096 px a side), and a whole job's extra seconds and peak memory per
reference under a quality preset (the oracle backend by default, whose model calls are nearly free, so
that the figures are the references' own work; ``--model tiny`` adds a model call per extra view).

``.venv/bin/python bench/bench_references.py`` (``--quality draft``, ``--counts 0,2,6``,
``--sizes 512,2048,4096``, ``--repeat 3``)."""

from __future__ import annotations

import argparse
import io
import json
import time
from dataclasses import replace

import _common


def art_at(glctx, mesh, side: int) -> bytes:
    """The mesh's front view as a PNG of ``side`` px a side on a plain background (no alpha: keyed)."""
    from PIL import Image

    from engine.io.samples import concept_art

    art = Image.open(io.BytesIO(concept_art(glctx, mesh, (0.0, 0.0), 512))).convert("RGBA")
    flat = Image.alpha_composite(Image.new("RGBA", art.size, (245, 245, 240, 255)), art).convert("RGB")
    buf = io.BytesIO()
    flat.resize((side, side), Image.Resampling.BICUBIC).save(buf, "PNG")
    return buf.getvalue()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quality", default="standard")
    ap.add_argument("--model", choices=("oracle", "tiny"), default="oracle")
    ap.add_argument("--counts", default="0,1,2,6", help="references per job")
    ap.add_argument("--sizes", default="512,2048,4096", help="reference sides (px) for the alignment")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()

    import torch

    from engine.backends.oracle import OracleBackend
    from engine.backends.tiny import load_tiny
    from engine.geometry.cameras import camera_from_direction, direction_from_angles
    from engine.geometry.raster import GLContext, rasterize
    from engine.io.reference_image import read_reference_bytes, subject_mask
    from engine.io.samples import concept_art, cup, procedural_texture
    from engine.meshdata import Material
    from engine.params import TextureParams
    from engine.pipeline.context import JobContext
    from engine.pipeline.references import align, read_references
    from engine.pipeline.texture import texture_mesh

    glctx = GLContext.create()
    base = cup(segments=48)
    a, b = (
        replace(base, materials=(Material("paint", image=procedural_texture(512, seed=s)),)) for s in (0, 7)
    )
    params = TextureParams(prompt="a cup", quality=args.quality)
    cam = camera_from_direction(direction_from_angles(0.0, 0.0))
    g = rasterize(
        glctx, a.normalized_vertices(), a.faces, [cam], params.resolution, face_mask=a.valid_faces()
    )
    silhouette = g.mask[0]

    rows = []
    for side in (int(s) for s in args.sizes.split(",")):
        data = art_at(glctx, a, side)
        rgba = read_reference_bytes(data, 2**26)
        mask = torch.from_numpy(subject_mask(rgba))
        for case, fn in (
            ("read (decode, reduce)", lambda d=data: read_reference_bytes(d, 2**26)),
            ("key the subject", lambda r=rgba: subject_mask(r)),
            ("align to the silhouette", lambda m=mask: align(m, silhouette)),
        ):
            timing = _common.time_calls(fn, args.repeat)
            rows.append({"case": f"{side} px: {case}", **timing, "target_s": None, "verdict": "n/a"})
        rows[-1]["iou"] = align(mask, silhouette).iou

    angles = [(0, 0), (-90, 0), (90, 0), (180, 0), (0, 60), (0, -60)]
    jobs = []
    for count in (int(c) for c in args.counts.split(",")):
        specs = [f"{az},{el}=r{k}.png" for k, (az, el) in enumerate(angles[:count])]
        images = {f"r{k}.png": concept_art(glctx, a, angles[k], params.resolution) for k in range(count)}
        p = TextureParams(prompt="a cup", quality=args.quality, references=specs or None)
        backend = OracleBackend(b) if args.model == "oracle" else load_tiny()
        times = []
        for _ in range(args.repeat):
            refs = read_references(p.references or (), images, 2**26)
            t0 = time.perf_counter()
            result = texture_mesh(base, JobContext(backend, glctx, p), references=refs)
            times.append(time.perf_counter() - t0)
        jobs.append(
            {
                "references": count,
                "median_s": round(sorted(times)[len(times) // 2], 2),
                "views": len(result.cameras),
                "peak_mb": result.metrics["memory"]["peak_bytes"] // 2**20,  # the job's, under its budget
                "within_budget": result.metrics["memory"]["within_budget"],
                "timings": {k: round(v, 2) for k, v in result.timings.items()},
            }
        )
    base_s = jobs[0]["median_s"] if jobs and jobs[0]["references"] == 0 else None
    for job in jobs:
        if base_s and job["references"]:
            job["extra_s_per_reference"] = round((job["median_s"] - base_s) / job["references"], 2)
    _common.report(f"references ({args.quality}, {args.model})", rows, {"jobs": jobs})
    print(json.dumps(jobs))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
