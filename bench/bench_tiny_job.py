"""Per-stage seconds of a whole ``tiny`` job (``load_tiny(seed=0)``: small random components, so the
output is noise; a timing benchmark only) on the generated torus, plus one ``write_outputs`` call.

Prints ``result.timings`` (uv, cameras, rasterize, diffuse, invert, bake), the total, ms per diffusion
step and the export seconds; no target.

Usage: .venv/bin/python bench/bench_tiny_job.py [--steps 50] [--views 8] [--resolution 256]
       [--texture-size 1024] [--invert-steps 20] [--invert-texture-size 256] [--no-write]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time

from _common import machine


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--views", type=int, default=8)
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--texture-size", type=int, default=1024)
    ap.add_argument("--invert-steps", type=int, default=20)
    ap.add_argument("--invert-texture-size", type=int, default=256)
    ap.add_argument("--sh-order", type=int, default=1)
    ap.add_argument("--no-write", action="store_true", help="skip timing write_outputs")
    args = ap.parse_args()

    from engine.backends.sd2 import load_tiny
    from engine.raster import GLContext
    from engine.samples import torus
    from engine.texture import STAGES, TextureParams, texture_mesh, write_outputs

    t0 = time.perf_counter()
    backend = load_tiny(seed=0)
    load_s = time.perf_counter() - t0
    mesh = torus()
    params = TextureParams(
        prompt="a wooden donut",
        steps=args.steps,
        views=args.views,
        resolution=args.resolution,
        texture_size=args.texture_size,
        sh_order=args.sh_order,
        invert=args.invert_steps > 0,
        invert_steps=args.invert_steps,
        invert_texture_size=args.invert_texture_size,
    )
    glctx = GLContext.create()
    try:
        t0 = time.perf_counter()
        result = texture_mesh(mesh, params, backend=backend, glctx=glctx)
        wall_s = time.perf_counter() - t0
        write_s = None
        if not args.no_write:
            with tempfile.TemporaryDirectory(prefix="meshtex-bench-") as tmp:
                t0 = time.perf_counter()
                write_outputs(glctx, result, tmp, mesh_name="torus")
                write_s = time.perf_counter() - t0
    finally:
        glctx.release()

    timings = {s: round(result.timings.get(s, 0.0), 3) for s in STAGES}
    total = sum(result.timings.values())
    per_step_ms = 1000 * result.timings["diffuse"] / args.steps
    print("# tiny_job")
    print(f"{'stage':<12} {'seconds':>9}")
    for stage, sec in timings.items():
        print(f"{stage:<12} {sec:>9.3f}")
    print(f"{'total':<12} {total:>9.3f}   (texture_mesh wall {wall_s:.3f} s; load_tiny {load_s:.3f} s)")
    print(f"diffusion: {per_step_ms:.1f} ms per step ({args.steps} steps, {args.views} views)")
    if write_s is not None:
        print(f"write_outputs: {write_s:.3f} s")
    print(
        json.dumps(
            {
                "benchmark": "tiny_job",
                "machine": machine(),
                "params": {k: v for k, v in vars(args).items() if k != "no_write"},
                "latent_texture_size": result.latent_texture_size,
                "inversion_steps_run": result.metrics["inversion"]["steps_run"],
                "seconds": timings,
                "total_s": round(total, 3),
                "texture_mesh_wall_s": round(wall_s, 3),
                "load_tiny_s": round(load_s, 3),
                "diffuse_ms_per_step": round(per_step_ms, 2),
                "write_outputs_s": None if write_s is None else round(write_s, 3),
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
