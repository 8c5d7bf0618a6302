"""G-buffers of 8 views at 512 x 512 of an 81,920-face icosphere; target <= 0.5 s per call.

Usage: .venv/bin/python bench/bench_gbuffers.py [--repeat N] [--views 8] [--resolution 512]
"""

from __future__ import annotations

import argparse

from _common import icosphere, report, spherical_uv, time_calls, verdict

TARGET_S = 0.5


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=3, help="timed calls (default 3)")
    ap.add_argument("--views", type=int, default=8)
    ap.add_argument("--resolution", type=int, default=512)
    ap.add_argument("--subdivisions", type=int, default=6, help="icosphere level (6 = 81,920 faces)")
    args = ap.parse_args()

    from engine.geometry.cameras import make_cameras
    from engine.geometry.raster import GLContext, rasterize

    vertices, faces = icosphere(args.subdivisions)
    uv = spherical_uv(vertices)
    cams = make_cameras(args.views)
    glctx = GLContext.create()
    try:
        gb = rasterize(glctx, vertices, faces, cams, args.resolution, uv=uv)  # warm-up: shader compile
        coverage = float(gb.mask.float().mean())
        stats = time_calls(
            lambda: rasterize(glctx, vertices, faces, cams, args.resolution, uv=uv), args.repeat
        )
        renderer = glctx.renderer
    finally:
        glctx.release()
    row = {
        "case": f"rasterize {args.views} views @ {args.resolution} ({len(faces)} faces)",
        **stats,
        "target_s": TARGET_S,
        "verdict": verdict(stats["median_s"], TARGET_S),
    }
    report(
        "gbuffers",
        [row],
        {"gl_renderer": renderer, "faces": len(faces), "vertices": len(vertices), "coverage": coverage},
    )


if __name__ == "__main__":
    main()
