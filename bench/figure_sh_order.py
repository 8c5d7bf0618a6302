"""Figure: SH order 1 lets views differ where order 0 cannot.

``texture_mesh`` on the generated torus (segments 48, rings 24, texture 256) with the ``oracle`` backend
whose per-view targets each carry their own colour shift (``color_shift=0.1, seed=1, perturb="targets"``),
10 steps, resolution 128, texture 512, no inversion, for several (sh_order, alpha). Per run:
``cross_view_spread`` of the decoded views, and the PSNR of the decoded views to each view's OWN
perturbed target (reference render + the oracle's per-view shift, clamped) and to the unshifted
reference, over the mesh mask. Order 0 forces one colour per texel (spread ~0, low PSNR to own target);
order 1 with a lower alpha lets the views follow their own shift.

Usage: .venv/bin/python bench/figure_sh_order.py [--steps 10] [--resolution 128]
"""

from __future__ import annotations

import argparse
import json
import time

from _common import machine

CASES = ((0, 0.9), (1, 0.9), (1, 0.5), (1, 0.0), (2, 0.5))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--texture-size", type=int, default=512)
    args = ap.parse_args()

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
        for order, alpha in CASES:
            oracle = OracleBackend(
                mesh, OracleOptions(color_shift=0.1, offset_px=0, seed=1, perturb="targets")
            )
            params = TextureParams(
                prompt="oracle",
                steps=args.steps,
                resolution=res,
                texture_size=args.texture_size,
                sh_order=order,
                alpha=alpha,
                invert=False,
            )
            t0 = time.perf_counter()
            result = texture_mesh(mesh, JobContext(oracle, glctx, params))
            seconds = time.perf_counter() - t0
            reference = render_textured(glctx, mesh, result.cameras, res, lit=False)
            own_target = (reference + oracle._shift).clamp(0.0, 1.0)
            mask = rasterize(glctx, mesh.normalized_vertices(), mesh.faces, result.cameras, res).mask
            views = result.views
            rows.append(
                {
                    "sh_order": order,
                    "alpha": alpha,
                    "cross_view_spread": round(result.metrics["cross_view_spread"], 4),
                    "psnr_own_target_db": round(psnr(views, own_target, mask), 2),
                    "psnr_reference_db": round(psnr(views, reference, mask), 2),
                    "latent_texture_size": result.latent_texture_size,
                    "seconds": round(seconds, 2),
                }
            )
            print(f"done order {order} alpha {alpha}: {rows[-1]}", flush=True)
    finally:
        glctx.release()
    print("| SH order | alpha | cross-view spread | PSNR to own target (dB) | PSNR to reference (dB) |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['sh_order']} | {r['alpha']} | {r['cross_view_spread']:.4f} "
            f"| {r['psnr_own_target_db']:.2f} | {r['psnr_reference_db']:.2f} |"
        )
    print(
        json.dumps({"figure": "sh_order", "machine": machine(), "params": vars(args), "rows": rows}, indent=2)
    )


if __name__ == "__main__":
    main()
