"""Back-projection of 8 views (512 x 512) into a 1024 x 1024 texture; target <= 0.3 s per call.

Inputs: G-buffers of an 81,920-face icosphere with spherical UVs from ``make_cameras(8)``, random images
and ``view_weights``. Times ``backproject`` in ``bilinear`` and ``nearest`` mode, plus one
``fit_texture`` run as an informational row (no target).

Usage: .venv/bin/python bench/bench_backproject.py [--repeat N] [--size 1024] [--no-fit]
"""

from __future__ import annotations

import argparse

from _common import icosphere, report, spherical_uv, time_calls, verdict

TARGET_S = 0.3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=3, help="timed calls per mode (default 3)")
    ap.add_argument("--views", type=int, default=8)
    ap.add_argument("--resolution", type=int, default=512, help="view resolution")
    ap.add_argument("--size", type=int, default=1024, help="texture size")
    ap.add_argument("--fit-repeat", type=int, default=1, help="fit_texture runs (default 1, it is slow)")
    ap.add_argument("--no-fit", action="store_true", help="skip the fit_texture row")
    args = ap.parse_args()

    import torch

    from engine.geometry.bake import fit_texture
    from engine.geometry.cameras import make_cameras
    from engine.geometry.project import backproject, view_weights
    from engine.geometry.raster import GLContext, rasterize

    vertices, faces = icosphere(6)
    glctx = GLContext.create()
    try:
        gb = rasterize(
            glctx, vertices, faces, make_cameras(args.views), args.resolution, uv=spherical_uv(vertices)
        )
    finally:
        glctx.release()
    torch.manual_seed(0)
    images = torch.rand(args.views, 3, args.resolution, args.resolution)
    weights = view_weights(gb.normal, gb.mask, gb.view_dirs)
    pixels = int((weights > 0).sum())

    rows = []
    for mode in ("bilinear", "nearest"):
        backproject(images, gb.uv, weights, args.size, mode=mode)  # warm-up
        stats = time_calls(lambda m=mode: backproject(images, gb.uv, weights, args.size, mode=m), args.repeat)
        rows.append(
            {
                "case": f"backproject {mode} {args.views}x{args.resolution} -> {args.size}",
                **stats,
                "target_s": TARGET_S,
                "verdict": verdict(stats["median_s"], TARGET_S),
            }
        )
    if not args.no_fit:
        stats = time_calls(lambda: fit_texture(images, gb.uv, weights, args.size), args.fit_repeat)
        rows.append(
            {
                "case": f"fit_texture {args.views}x{args.resolution} -> {args.size} (info)",
                **stats,
                "target_s": None,
                "verdict": "n/a",
            }
        )
    report("backproject", rows, {"weighted_pixels": pixels, "texture_size": args.size})


if __name__ == "__main__":
    main()
