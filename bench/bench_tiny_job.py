"""Per-stage seconds of a whole ``tiny`` job (``load_tiny(seed=0)``: small random components, so the
output is noise; a timing benchmark only) on the generated torus or ``--mesh``, plus one
``write_outputs`` call: end to end is load_mesh + texture_mesh + write_outputs with the model resident
(as in a worker); ``cold`` adds building the model.

``--quality draft|standard|high`` takes a preset (the options below then override it); without it the
options' own defaults apply. Target: ``--quality draft`` on Spot (``--mesh
../shared/meshes/spot/spot_triangulated.obj``) ends in under 30 s end to end on this 2-core machine.

Usage: .venv/bin/python bench/bench_tiny_job.py [--quality draft] [--mesh PATH] [--steps 50] [--views 8]
       [--resolution 256] [--texture-size 1024] [--invert-steps 20] [--invert-texture-size 256] [--no-write]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time

from _common import machine

OWN_DEFAULTS = {"steps": 50, "views": 8, "resolution": 256, "texture_size": 1024, "invert_steps": 20}
TARGET_DRAFT_S = 30.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quality", choices=("draft", "standard", "high"), default=None)
    ap.add_argument("--mesh", default=None, help="a mesh file (default: the generated torus)")
    ap.add_argument("--steps", type=int, default=None, help="default 50 (or the preset's)")
    ap.add_argument("--views", type=int, default=None, help="default 8 (or the preset's)")
    ap.add_argument("--resolution", type=int, default=None, help="default 256 (or the preset's)")
    ap.add_argument("--texture-size", type=int, default=None, help="default 1024 (or the preset's)")
    ap.add_argument("--invert-steps", type=int, default=None, help="default 20 (or the preset's)")
    ap.add_argument("--invert-texture-size", type=int, default=256)
    ap.add_argument("--sh-order", type=int, default=1)
    ap.add_argument(
        "--fill-views",
        default=None,
        type=lambda t: t if t == "auto" else int(t),
        help="fill views (default: the preset's; 0 for the figures from before the fill stage)",
    )
    ap.add_argument("--no-write", action="store_true", help="skip timing write_outputs")
    args = ap.parse_args()

    from engine.backends.tiny import load_tiny
    from engine.geometry.raster import GLContext
    from engine.io.mesh import load_mesh
    from engine.io.samples import torus
    from engine.params import TextureParams
    from engine.pipeline.context import JobContext
    from engine.pipeline.outputs import write_outputs
    from engine.pipeline.texture import STAGES, texture_mesh

    t0 = time.perf_counter()
    backend = load_tiny(seed=0)
    load_s = time.perf_counter() - t0
    given = {k: getattr(args, k) for k in OWN_DEFAULTS if getattr(args, k) is not None}
    chosen = given if args.quality else {**OWN_DEFAULTS, **given}
    glctx = GLContext.create()
    try:
        t_start = time.perf_counter()
        mesh = load_mesh(args.mesh) if args.mesh else torus()
        mesh_s = time.perf_counter() - t_start
        params = TextureParams(
            prompt="a spotted cow" if args.mesh else "a wooden donut",
            quality=args.quality or "standard",
            sh_order=args.sh_order,
            invert_texture_size=args.invert_texture_size,
            **({"fill_views": args.fill_views} if args.fill_views is not None else {}),
            **chosen,
        )
        t0 = time.perf_counter()
        result = texture_mesh(mesh, JobContext(backend, glctx, params))
        wall_s = time.perf_counter() - t0
        write_s = None
        if not args.no_write:
            with tempfile.TemporaryDirectory(prefix="meshtex-bench-") as tmp:
                t0 = time.perf_counter()
                write_outputs(glctx, result, tmp, mesh_name="torus")
                write_s = time.perf_counter() - t0
        end_to_end_s = time.perf_counter() - t_start
    finally:
        glctx.release()

    timings = {s: round(result.timings.get(s, 0.0), 3) for s in STAGES}
    total = sum(result.timings.values())
    per_step_ms = 1000 * result.timings["diffuse"] / params.steps
    print(f"# tiny_job ({args.mesh or 'torus'}, quality {args.quality or 'explicit'})")
    print(f"{'stage':<12} {'seconds':>9}")
    for stage, sec in timings.items():
        print(f"{stage:<12} {sec:>9.3f}")
    print(f"{'total':<12} {total:>9.3f}   (texture_mesh wall {wall_s:.3f} s; load_tiny {load_s:.3f} s)")
    print(f"diffusion: {per_step_ms:.1f} ms per step ({params.steps} steps, {params.views} views)")
    if write_s is not None:
        print(f"write_outputs: {write_s:.3f} s")
    verdict = "n/a"
    if args.quality == "draft" and not args.no_write:
        verdict = "pass" if end_to_end_s <= TARGET_DRAFT_S else "FAIL"
    print(f"end to end: {end_to_end_s:.2f} s (load_mesh {mesh_s:.2f} s); cold {end_to_end_s + load_s:.2f} s")
    print(f"verdict (draft <= {TARGET_DRAFT_S:.0f} s end to end): {verdict}")
    print(
        json.dumps(
            {
                "benchmark": "tiny_job",
                "machine": machine(),
                "params": params.model_dump(mode="json"),
                "mesh": args.mesh or "torus",
                "latent_texture_size": result.latent_texture_size,
                "inversion_steps_run": result.metrics["inversion"]["steps_run"],
                "seconds": timings,
                "total_s": round(total, 3),
                "texture_mesh_wall_s": round(wall_s, 3),
                "load_tiny_s": round(load_s, 3),
                "diffuse_ms_per_step": round(per_step_ms, 2),
                "write_outputs_s": None if write_s is None else round(write_s, 3),
                "end_to_end_s": round(end_to_end_s, 3),
                "verdict": verdict,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
