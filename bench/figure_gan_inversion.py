"""Figure: GAN inversion (Alg. 2) repairs views that the decoder makes disagree.

``texture_mesh`` on the generated torus (segments 48, rings 24, texture 256), re-unwrapped (``uv="unwrap"``),
with the ``oracle`` backend whose decoder shifts each view's colours and offsets it by up to 1 pixel
(``color_shift=0.08, offset_px=1, seed=3, perturb="decoder"``), 10 steps, resolution 256, texture 512,
without inversion, and with it (40 steps, 256 inversion texture) in two forms: each iteration's
average from the previous iteration's decodes (the default: one decode-and-backward of every view per
iteration) and from a fresh no-grad decode (Alg. 2 as written: one more decode per iteration).
Per run: ``cross_view_spread`` of the decoded views, ``metrics["seam"]`` and the PSNR of the baked
texture rendered at the job's cameras vs the reference render, over the mesh mask.

Usage: .venv/bin/python bench/figure_gan_inversion.py [--steps 10] [--invert-steps 40]
"""

from __future__ import annotations

import argparse
import json
import time

from _common import machine


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--texture-size", type=int, default=512)
    ap.add_argument("--invert-steps", type=int, default=40)
    ap.add_argument("--invert-texture-size", type=int, default=256)
    args = ap.parse_args()

    import functools

    import engine.pipeline.inversion as texture_module
    from engine.backends.oracle import OracleBackend, OracleOptions
    from engine.geometry.project import psnr
    from engine.geometry.raster import GLContext, rasterize
    from engine.geometry.render import render_textured
    from engine.io.samples import torus
    from engine.params import TextureParams
    from engine.pipeline.context import JobContext
    from engine.pipeline.texture import texture_mesh

    mesh = torus(segments=48, rings=24, texture_size=256)
    res = args.resolution
    rows = []
    glctx = GLContext.create()
    try:
        plain = texture_module.gan_inversion
        for invert, average in ((False, "-"), (True, "previous_iteration"), (True, "fresh")):
            texture_module.gan_inversion = functools.partial(plain, fresh_average=average == "fresh")
            oracle = OracleBackend(
                mesh, OracleOptions(color_shift=0.08, offset_px=1, seed=3, perturb="decoder")
            )
            params = TextureParams(
                prompt="oracle",
                steps=args.steps,
                resolution=res,
                texture_size=args.texture_size,
                uv="unwrap",
                invert=invert,
                invert_steps=args.invert_steps,
                invert_texture_size=args.invert_texture_size,
            )
            t0 = time.perf_counter()
            result = texture_mesh(mesh, JobContext(oracle, glctx, params))
            seconds = time.perf_counter() - t0
            reference = render_textured(glctx, mesh, result.cameras, res, lit=False)
            baked = render_textured(
                glctx, result.mesh, result.cameras, res, texture=result.texture, lit=False
            )
            mask = rasterize(glctx, mesh.normalized_vertices(), mesh.faces, result.cameras, res).mask
            m = result.metrics
            rows.append(
                {
                    "invert": invert,
                    "average": average,
                    "inversion_steps_run": m["inversion"]["steps_run"],
                    "cross_view_spread_before_inversion": round(m["cross_view_spread_before_inversion"], 4),
                    "cross_view_spread": round(m["cross_view_spread"], 4),
                    "seam": round(m["seam"], 4),
                    "psnr_texture_vs_reference_db": round(psnr(baked, reference, mask), 2),
                    "uv_mode": m["uv"]["mode"],
                    "seconds": round(seconds, 2),
                }
            )
            print(f"done invert={invert}: {rows[-1]}", flush=True)
    finally:
        texture_module.gan_inversion = plain
        glctx.release()
    print("| inversion | average | steps run | cross-view spread | seam | PSNR vs reference (dB) | seconds |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {'on' if r['invert'] else 'off'} | {r['average']} | {r['inversion_steps_run']} "
            f"| {r['cross_view_spread']:.4f} | {r['seam']:.4f} | {r['psnr_texture_vs_reference_db']:.2f} "
            f"| {r['seconds']:.1f} |"
        )
    print(
        json.dumps(
            {"figure": "gan_inversion", "machine": machine(), "params": vars(args), "rows": rows}, indent=2
        )
    )


if __name__ == "__main__":
    main()
