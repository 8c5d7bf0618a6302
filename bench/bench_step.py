"""The engine's own work per diffusion step (no UNet): render the views' latents from the SH latent
texture, back-project them and solve the SH least squares; 8 views, 64x64 latents, a 196x196 latent
texture with 4 channels, SH order 0, 1 and 2, alpha 0.9. Target: fast path <= 15 ms per step for order 1.

Inputs: G-buffers of a UV-mapped icosphere(5) (spherical UVs) at 64x64 from ``make_cameras(8)``;
``view_weights``; a random SH texture and random latents (seed 0).

(a) fast path: ``SHProjector.render(u)`` + ``SHProjector.fuse(x)`` (what ``texture_mesh`` runs per step;
the projector is built once, outside the timing; its build time is a separate row);
(b) plain path: ``render_sh(u, uv, dirs, "nearest")`` + ``sh_fuse(x, uv, w, dirs, T, order, alpha)``.

Usage: .venv/bin/python bench/bench_step.py [--repeat 30] [--views 8] [--latent 64] [--size 196]
"""

from __future__ import annotations

import argparse
import json

from _common import icosphere, machine, spherical_uv, time_calls, verdict

TARGET_S = 0.015  # order 1, fast path
CHANNELS = 4


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=30, help="timed steps per case (default 30)")
    ap.add_argument("--views", type=int, default=8)
    ap.add_argument("--latent", type=int, default=64, help="latent resolution (default 64)")
    ap.add_argument("--size", type=int, default=196, help="latent texture size (default 196)")
    ap.add_argument("--alpha", type=float, default=0.9)
    ap.add_argument("--orders", type=int, nargs="+", default=[0, 1, 2])
    args = ap.parse_args()

    import torch

    from engine.geometry.cameras import make_cameras
    from engine.geometry.project import SHProjector, SHTexture, render_sh, sh_fuse, view_weights
    from engine.geometry.raster import GLContext, rasterize

    vertices, faces = icosphere(5)
    glctx = GLContext.create()
    try:
        gb = rasterize(
            glctx, vertices, faces, make_cameras(args.views), args.latent, uv=spherical_uv(vertices)
        )
    finally:
        glctx.release()
    w = view_weights(gb.normal, gb.mask, gb.view_dirs)
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(args.views, CHANNELS, args.latent, args.latent, generator=gen)

    rows = []
    for order in args.orders:
        k = (order + 1) ** 2
        u = SHTexture(
            torch.randn(k, CHANNELS, args.size, args.size, generator=gen), torch.ones(args.size, args.size)
        )
        target = TARGET_S if order == 1 else None

        def build(o=order):
            return SHProjector(gb.uv, w, gb.view_dirs, args.size, o, args.alpha)

        build_stats = time_calls(build, 3)
        proj = build()
        # the fast path must give the plain path's answer
        fast = proj.fuse(proj.render(u).contiguous())
        plain = sh_fuse(
            render_sh(u, gb.uv, gb.view_dirs, "nearest"), gb.uv, w, gb.view_dirs, args.size, order, args.alpha
        )
        max_diff = float((fast.coeffs - plain.coeffs).abs().max())

        def fast_step(p=proj, t=u):
            p.render(t)
            p.fuse(x)

        def plain_step(o=order, t=u):
            render_sh(t, gb.uv, gb.view_dirs, "nearest")
            sh_fuse(x, gb.uv, w, gb.view_dirs, args.size, o, args.alpha)

        fast_step()  # warm-up
        plain_step()
        for case, fn, tgt in (
            (f"order {order} fast render+fuse", fast_step, target),
            (f"order {order} plain render_sh+sh_fuse", plain_step, None),
        ):
            stats = time_calls(fn, args.repeat)
            rows.append(
                {
                    "case": case,
                    **stats,
                    "target_s": tgt,
                    "verdict": verdict(stats["median_s"], tgt),
                    "order": order,
                }
            )
        rows.append(
            {
                "case": f"order {order} SHProjector build (info)",
                **build_stats,
                "target_s": None,
                "verdict": "n/a",
                "order": order,
                "fast_vs_plain_max_abs_diff": max_diff,
            }
        )
    print(f"{'case':<44} {'median_ms':>10} {'min_ms':>8} {'target_ms':>10}  verdict")
    for r in rows:  # per-step figures are in ms here
        r["median_ms"] = round(1000 * r["median_s"], 2)
        r["min_ms"] = round(1000 * r["min_s"], 2)
        r["times_ms"] = [round(1000 * t, 2) for t in r.pop("times_s")]
        tgt = "-" if r["target_s"] is None else f"{1000 * r['target_s']:.0f}"
        print(f"{r['case']:<44} {r['median_ms']:>10.2f} {r['min_ms']:>8.2f} {tgt:>10}  {r['verdict']}")
    print(
        json.dumps(
            {
                "benchmark": "step",
                "machine": machine(),
                "views": args.views,
                "latent_resolution": args.latent,
                "latent_texture_size": args.size,
                "channels": CHANNELS,
                "alpha": args.alpha,
                "weighted_pixels": int((w > 0).sum()),
                "results": rows,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
