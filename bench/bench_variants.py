"""Variants: one job with several looks against one job per look.

A job with ``variants`` runs the geometry stages (uv, cameras, rasterize) once, denoises every look
together (one UNet call per look per step with ``variant_alpha`` 0, the looks' rows batched into shared
calls when it is > 0), then inverts, fills and bakes each look; the fill's visibility and plan are
geometry and are kept from the first look for the others.

- ``time``: on this host with ``tiny`` (``load_tiny(seed=0)``; its output is noise, a timing benchmark
  only), one job with 4 variants (``prompt`` unset, 4 ``variants``) against 4 single jobs with the same
  prompts and seeds, in one run (order: single 1, single 2, the variants job, single 3, single 4, so
  that a change in the machine's load falls on both sides), on a real mesh that needs an unwrap (Spot
  with ``uv="unwrap"``, or ``--mesh ogre``; skipped when ``/work/shared`` is absent) and on the generated
  torus (its own UVs), with ``fill_views`` 0 and one row with the default fill (``auto``); then
  ``variant_alpha`` 0 / 0.03 / 0.3 on the torus (batched UNet calls). The ``draft`` preset with
  ``--steps 10 --views 4 --resolution 128`` by default. One warm-up job first. Reports per-stage
  seconds (``result.timings``; the 4 single jobs summed), their ratio and the saving by stage, and
  whether each look's texture equals its own single job's.
- ``flops``: the FLOP-count estimate for ``standard`` (50 steps, 8 views, 512, 40 inversion steps, fill
  auto) on a GPU, 1 look against 4: the per-call figures of ``bench_fill.py flops`` (full-size SD2-depth
  UNet call with CFG, VAE decode and encode at 512², ``torch.utils.flop_counter`` on the meta device)
  plus the text encoder counted the same way; what scales with the looks and what is shared; seconds at
  the effective throughput that ``docs/benchmarks.md`` section 6 implies (its "10-18 s each by a FLOP
  count" for ``standard`` at 8 views, whose main pass is 3,098 TFLOP: 172-310 TFLOP/s).
- ``alignment``: what ``variant_alpha`` does, with the oracle (its answer is known): two looks whose
  references are one checker in two colourings, each view's target offset differently per look;
  the edge agreement (correlation of the looks' edge maps) and the colour separation at alpha 0 to 0.97.

On a 2-core host that other processes share, run it with ``OMP_WAIT_POLICY=PASSIVE``: with OpenMP's
default spin-waiting, a tiny UNet call took 1.1-1.4 s instead of 0.09 s while another process held a
core (the value is recorded in the JSON).

``OMP_WAIT_POLICY=PASSIVE .venv/bin/python bench/bench_variants.py time|flops|alignment|all
[--mesh spot|ogre|PATH] [--steps 10] [--views 4] [--resolution 128] [--invert-steps N]
[--rows mesh,mesh-fill,torus,alpha] [--out FILE]``
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import sys
import time
from pathlib import Path

import _common

SHARED = Path(__file__).resolve().parent.parent.parent / "shared" / "meshes"
GEOMETRY = ("uv", "cameras", "rasterize")
MODEL = ("diffuse", "invert", "fill", "bake")
STAGES = GEOMETRY + MODEL
ROWS = {"mesh", "mesh-fill", "torus", "alpha"}
LOOKS = (
    ("wood", "a carved wooden", 11),
    ("marble", "a white marble", 12),
    ("gold", "a polished golden", 13),
    ("rust", "a rusty iron", 14),
)
# docs/benchmarks.md section 6: the full-size standard:8 run is "about 10-18 s by a FLOP count"; its main
# pass is 3,098 TFLOP (section 18.2, bench_fill.py flops): 3098/18 = 172 and 3098/10 = 310 TFLOP/s
THROUGHPUT_TFLOPS = (172.0, 310.0)


# --------------------------------------------------------------------------------------------------
# time


def _mesh(name: str):
    from engine.io.mesh import load_mesh
    from engine.io.samples import torus

    if name == "torus":
        return torus(), "auto"
    if name == "spot":
        return load_mesh(SHARED / "spot" / "spot_triangulated.obj"), "unwrap"
    if name == "ogre":
        return load_mesh(SHARED / "ogre" / "ogre.obj"), "unwrap"
    return load_mesh(name), "unwrap"


def _stage_seconds(timings: dict) -> dict:
    return {s: float(timings.get(s, 0.0)) for s in STAGES}


def _run(mesh, params, backend, glctx) -> tuple[object, float]:
    from engine.pipeline.context import JobContext
    from engine.pipeline.texture import texture_mesh

    t0 = time.perf_counter()
    result = texture_mesh(mesh, JobContext(backend, glctx, params))
    return result, time.perf_counter() - t0


def compare(name: str, mesh, uv: str, base: dict, backend, glctx, fill) -> dict:
    """4 single jobs against one job with the 4 looks as variants; per-stage seconds of each."""
    from engine.params import TextureParams

    noun = "donut" if name == "torus" else "statue"
    looks = [(label, f"{adj} {noun}", seed) for label, adj, seed in LOOKS]
    common = {**base, "uv": uv, "fill_views": fill}
    singles = [TextureParams(prompt=p, seed=s, **common) for _, p, s in looks]
    joint = TextureParams(variants=[{"name": n, "prompt": p, "seed": s} for n, p, s in looks], **common)
    order = [("single", 0), ("single", 1), ("variants", None), ("single", 2), ("single", 3)]
    single_results: list = [None] * len(singles)
    single_walls = [0.0] * len(singles)
    for kind, i in order:
        if kind == "single":
            single_results[i], single_walls[i] = _run(mesh, singles[i], backend, glctx)
        else:
            joint_result, joint_wall = _run(mesh, joint, backend, glctx)
    s_stage = {s: sum(_stage_seconds(r.timings)[s] for r in single_results) for s in STAGES}
    v_stage = _stage_seconds(joint_result.timings)
    diffs = [
        float((look.texture() - single.texture).abs().max())
        for look, single in zip(joint_result.looks, single_results, strict=True)
    ]
    row = {
        "mesh": name,
        "faces": int(mesh.num_faces),
        "uv": uv,
        "uv_method": joint_result.uv_report.method or joint_result.uv_report.mode,
        "fill_views": fill,
        "looks": len(looks),
        "singles_s": {s: round(v, 3) for s, v in s_stage.items()},
        "variants_s": {s: round(v, 3) for s, v in v_stage.items()},
        "ratio": {s: round(s_stage[s] / v_stage[s], 2) if v_stage[s] > 0 else None for s in STAGES},
        "saving_s": {s: round(s_stage[s] - v_stage[s], 3) for s in STAGES},
        "singles_total_s": round(sum(s_stage.values()), 2),
        "variants_total_s": round(sum(v_stage.values()), 2),
        "singles_wall_s": round(sum(single_walls), 2),
        "variants_wall_s": round(joint_wall, 2),
        "single_walls_s": [round(w, 2) for w in single_walls],
        "max_abs_texture_diff": max(diffs),
        "same_textures": all(d == 0.0 for d in diffs),
    }
    row["inversion_steps_run"] = {
        "singles": [r.metrics["inversion"]["steps_run"] for r in single_results],
        "variants": [v["inversion"]["steps_run"] for v in joint_result.metrics["variants"]],
    }
    row["chunks"] = {  # the memory budget's chunk of each stage (views per batched call)
        "singles": [
            {k: v.get("chunk") for k, v in r.metrics["memory"]["stages"].items()} for r in single_results
        ],
        "variants": {k: v.get("chunk") for k, v in joint_result.metrics["memory"]["stages"].items()},
    }
    row["total_ratio"] = round(row["singles_total_s"] / row["variants_total_s"], 2)
    if fill != 0:  # the fill's shared part: visibility and pick, once per variants job
        parts = [r.metrics["fill"].get("seconds", {}) for r in single_results]
        first = joint_result.metrics["fill"].get("seconds", {})
        row["fill_shared_s"] = {
            "singles": round(sum(p.get("visibility", 0) + p.get("pick", 0) for p in parts), 3),
            "variants": round(first.get("visibility", 0) + first.get("pick", 0), 3),
        }
        row["fill_view_counts"] = {
            "singles": [len(r.fill_cameras) for r in single_results],
            "variants": [v["fill_views"] for v in joint_result.metrics["variants"]],
        }
    return row


def alphas(mesh, uv: str, base: dict, backend, glctx, values: list[float]) -> list[dict]:
    """The variants job at each variant_alpha: > 0 batches the looks' rows into shared UNet calls."""
    from engine.params import TextureParams

    looks = [(label, f"{adj} donut", seed) for label, adj, seed in LOOKS]
    rows = []
    for a in values:
        params = TextureParams(
            variants=[{"name": n, "prompt": p, "seed": s} for n, p, s in looks],
            variant_alpha=a,
            uv=uv,
            fill_views=0,
            **base,
        )
        result, wall = _run(mesh, params, backend, glctx)
        unet = result.metrics["memory"]["stages"].get("unet", {})
        rows.append(
            {
                "variant_alpha": a,
                "seconds": {s: round(v, 3) for s, v in _stage_seconds(result.timings).items()},
                "diffuse_ms_per_step": round(1000 * result.timings["diffuse"] / params.steps, 1),
                "unet_chunk": unet.get("chunk"),
                "inversion_steps_run": [v["inversion"]["steps_run"] for v in result.metrics["variants"]],
                "wall_s": round(wall, 2),
            }
        )
        print(json.dumps(rows[-1]), flush=True)
    return rows


def print_compare(row: dict) -> None:
    print(
        f"\n# {row['mesh']} ({row['faces']} faces, uv {row['uv']}: {row['uv_method']}), "
        f"fill_views {row['fill_views']}: 4 single jobs against one job with 4 variants"
    )
    print(f"{'stage':<10} {'4 singles s':>12} {'variants s':>11} {'ratio':>6} {'saving s':>9}")
    for s in STAGES:
        r = row["ratio"][s]
        print(
            f"{s:<10} {row['singles_s'][s]:>12.3f} {row['variants_s'][s]:>11.3f} "
            f"{'-' if r is None else f'{r:.2f}':>6} {row['saving_s'][s]:>9.3f}"
        )
    print(
        f"{'total':<10} {row['singles_total_s']:>12.2f} {row['variants_total_s']:>11.2f} "
        f"{row['total_ratio']:>6.2f} {row['singles_total_s'] - row['variants_total_s']:>9.2f}"
    )
    print(
        f"wall: singles {row['singles_wall_s']} s {row['single_walls_s']}, variants {row['variants_wall_s']}"
    )
    print(
        f"same textures as the single jobs: {row['same_textures']} (max |diff| {row['max_abs_texture_diff']})"
    )
    if "fill_shared_s" in row:
        print(f"fill visibility + pick: {row['fill_shared_s']}; fill views {row['fill_view_counts']}")


def time_mode(args) -> dict:
    from engine.backends.tiny import load_tiny
    from engine.geometry.raster import GLContext
    from engine.params import TextureParams

    base = {"quality": "draft", "steps": args.steps, "views": args.views, "resolution": args.resolution}
    if args.invert_steps is not None:
        base["invert_steps"] = args.invert_steps
    rows = set(args.rows.split(","))
    if rows - ROWS:
        raise SystemExit(f"--rows: unknown {sorted(rows - ROWS)}; choose from {sorted(ROWS)}")
    if rows & {"mesh", "mesh-fill"} and args.mesh in ("spot", "ogre") and not SHARED.exists():
        print(f"skipped the real mesh's rows: {SHARED} is absent", flush=True)
        rows -= {"mesh", "mesh-fill"}
    plan = [(args.mesh, 0)] * ("mesh" in rows) + [(args.mesh, "auto")] * ("mesh-fill" in rows)
    plan += [("torus", 0)] * ("torus" in rows)
    backend = load_tiny(seed=0)
    glctx = GLContext.create()
    out: dict = {"params": base, "renderer": glctx.renderer, "rows": []}
    t_all = time.perf_counter()
    try:
        torus_mesh, torus_uv = _mesh("torus")
        t0 = time.perf_counter()  # warm-up: kernels, shaders, the text encoder's first call
        warm = TextureParams(prompt="warm-up", **{**base, "steps": 2, "invert_steps": 1})
        _run(torus_mesh, warm, backend, glctx)
        out["warmup_s"] = round(time.perf_counter() - t0, 2)
        loaded = {"torus": (torus_mesh, torus_uv)}
        for name, fill in plan:
            mesh, uv = loaded.get(name) or _mesh(name)
            loaded[name] = (mesh, uv)
            row = compare(name, mesh, uv, base, backend, glctx, fill)
            print_compare(row)
            out["rows"].append(row)
        if "alpha" in rows:
            print("\n# variant_alpha on the torus (the variants job only)", flush=True)
            out["alpha"] = alphas(torus_mesh, torus_uv, base, backend, glctx, [0.0, 0.03, 0.3])
            print(
                f"{'alpha':>6} {'diffuse s':>10} {'ms/step':>8} {'chunk':>6} {'invert s':>9} {'total s':>8}"
            )
            for r in out["alpha"]:
                sec = r["seconds"]
                print(
                    f"{r['variant_alpha']:>6} {sec['diffuse']:>10.3f} {r['diffuse_ms_per_step']:>8} "
                    f"{r['unet_chunk']!s:>6} {sec['invert']:>9.3f} {sum(sec.values()):>8.2f}"
                    f"  inversion steps {r['inversion_steps_run']}"
                )
    finally:
        glctx.release()
    out["elapsed_s"] = round(time.perf_counter() - t_all, 1)
    return out


# --------------------------------------------------------------------------------------------------
# flops


def text_encoder_tflops(sequences: int) -> float:
    """TFLOP of the full-size text encoder over ``sequences`` prompts of 77 tokens (meta device)."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from engine.backends.tiny import sd2_depth_architecture

    backend, _ = sd2_depth_architecture("full", device="meta")
    ids = torch.zeros(sequences, 77, dtype=torch.long, device="meta")
    with FlopCounterMode(display=False) as fc:
        backend.text_encoder(ids)
    return fc.get_total_flops() / 1e12


def flops_mode() -> dict:
    import bench_fill

    with contextlib.redirect_stdout(io.StringIO()):
        fill_flops = bench_fill.flops()  # the per-call figures and its standard main-pass model (TFLOP)
    per_call, parts = fill_flops["tflops"], fill_flops["main_pass_parts_tflops"]
    views = 8
    text_per_seq = text_encoder_tflops(1)
    # per look: a single job's model stages at standard (bench_fill.py's main-pass model), by part
    per_look = {
        "text encoder (8 prompts + 8 negatives)": 2 * views * text_per_seq,
        "UNet, 8 views x 50 steps (CFG batch 2)": parts["unet"],
        "VAE decodes: 2 per view + 3 per view per inversion step": parts["decode"],
    }
    # bench_fill's fill view (50 UNet calls, a decode, an encode) and its prompt and negative
    per_fill_view = fill_flops["per_fill_view_tflops"] + 2 * text_per_seq
    # fill views at standard (docs/benchmarks.md 18.1): teapot 1, ogre 3, milk truck 8 (the cap)
    fill_counts = {"teapot": 1, "ogre": 3, "milk truck": 8}
    rows = []
    for mesh, f in fill_counts.items():
        one = sum(per_look.values()) + f * per_fill_view
        rows.append(
            {
                "mesh": mesh,
                "fill_views": f,
                "one_look_tflop": round(one, 1),
                "four_looks_tflop": round(4 * one, 1),
                "h100_s_one": [round(one / t, 1) for t in reversed(THROUGHPUT_TFLOPS)],
                "h100_s_four": [round(4 * one / t, 1) for t in reversed(THROUGHPUT_TFLOPS)],
            }
        )
    out = {
        "per_call_tflop": {**per_call, "text_encoder_per_sequence": round(text_per_seq, 4)},
        "per_look_tflop": {k: round(v, 1) for k, v in per_look.items()},
        "per_fill_view_tflop": round(per_fill_view, 2),
        "throughput_tflops_assumed": list(THROUGHPUT_TFLOPS),
        "rows": rows,
        "shared_once_per_job": [
            "uv (xatlas or the projection atlas; CPU)",
            "cameras",
            "rasterize: image and latent G-buffers, view weights, chart mask, depth condition (GL)",
            "the SH projector's build (in diffuse)",
            "fill: visibility of fill_candidates + views, and the plan (GL and splats)",
        ],
        "per_look": [
            "prompt encoding",
            "UNet CFG calls (diffuse)",
            "decodes and the inversion's decode + backward (invert)",
            "fill: known bake, encode of the known pixels, the fill views' diffusion and decode",
            "bake (fit_texture, CPU/GPU arithmetic, no model)",
        ],
    }
    print("# flops: standard (50 steps, 8 views, 512, 40 inversion steps, fill auto), full-size SD2-depth")
    for k, v in out["per_look_tflop"].items():
        print(f"per look   {k:<58} {v:>9.1f} TFLOP")
    print(f"per fill view (50 UNet calls, decode, encode, prompts)          {per_fill_view:>19.2f} TFLOP")
    lo, hi = THROUGHPUT_TFLOPS
    head = f"{'mesh':<11} {'fill':>4} {'1 look TFLOP':>13} {'4 looks TFLOP':>14}"
    print(f"\n{head}  H100 s, {hi:.0f}-{lo:.0f} TFLOP/s: 1 look / 4 looks")
    for r in rows:
        one, four = r["h100_s_one"], r["h100_s_four"]
        print(
            f"{r['mesh']:<11} {r['fill_views']:>4} {r['one_look_tflop']:>13.1f} "
            f"{r['four_looks_tflop']:>14.1f}  {one[0]}-{one[1]} / {four[0]}-{four[1]}"
        )
    return out


def alignment_mode(values: list[float]) -> list[dict]:
    """How ``variant_alpha`` lines the looks up, with the oracle (a known answer): two references, one
    checker on a torus in two colourings (red/white, blue/yellow), each view's target offset by up to 4
    pixels differently per look (so independent looks put their edges in different places). Edge
    agreement: the Pearson correlation of the two looks' edge maps (|d luminance| along u plus along v,
    tests/engine/pipeline/test_variants.py: edge_agreement); colour separation: the L1 distance of their mean
    colours."""
    import dataclasses

    import numpy as np
    import torch

    from engine.backends.oracle import OracleBackend, OracleOptions
    from engine.geometry.raster import GLContext
    from engine.io.samples import torus
    from engine.meshdata import Material
    from engine.params import TextureParams
    from engine.pipeline.context import JobContext
    from engine.pipeline.texture import texture_mesh

    base = torus(segments=48, rings=24, texture_size=64)
    y, x = np.mgrid[0:256, 0:256]
    cells = ((x // 32 + y // 32) % 2).astype(bool)[..., None]

    def coloured(a, b):
        image = np.where(cells, np.array((*a, 255), np.uint8), np.array((*b, 255), np.uint8)).astype(np.uint8)
        return dataclasses.replace(base, materials=(Material("checker", image=image),))

    def edges(t: torch.Tensor) -> torch.Tensor:
        lum = t.mean(0)
        return ((lum[:, 1:] - lum[:, :-1]).abs()[:-1] + (lum[1:] - lum[:-1]).abs()[:, :-1]).flatten()

    red, blue = coloured((220, 40, 40), (240, 240, 240)), coloured((40, 60, 220), (240, 220, 40))
    looks = [{"name": "red", "prompt": "red"}, {"name": "blue", "prompt": "blue", "seed": 1}]
    glctx = GLContext.create()
    rows = []
    print(f"{'variant_alpha':>13} {'edge agreement':>15} {'colour separation':>18}")
    for alpha in values:
        backend = OracleBackend(red, OracleOptions(offset_px=4, seed=1), looks={"red": red, "blue": blue})
        params = TextureParams(
            variants=looks,
            variant_alpha=alpha,
            steps=10,
            resolution=128,
            texture_size=512,
            views=6,
            invert=False,
            fill_views=0,
            latent_texture_size=128,
            uv="keep",
        )
        result = texture_mesh(red, JobContext(backend, glctx, params))
        a, b = result.looks[0].texture(), result.looks[1].texture()
        agreement = float(torch.corrcoef(torch.stack([edges(a), edges(b)]))[0, 1])
        separation = float((a.mean((1, 2)) - b.mean((1, 2))).abs().sum())
        rows.append({"variant_alpha": alpha, "edge_agreement": agreement, "colour_separation": separation})
        print(f"{alpha:>13} {agreement:>15.3f} {separation:>18.3f}")
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("what", choices=("time", "flops", "alignment", "all"))
    ap.add_argument("--mesh", default="spot", help="spot (uv unwrap), ogre, or a mesh file (uv unwrap)")
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--views", type=int, default=4)
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--invert-steps", type=int, default=None, help="default: the draft preset's (10)")
    ap.add_argument(
        "--rows",
        default=",".join(sorted(ROWS)),
        help="time mode's rows: mesh (fill 0), mesh-fill (fill auto), torus (fill 0), alpha (the torus at "
        "variant_alpha 0, 0.03, 0.3); default all",
    )
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    report: dict = {
        "benchmark": "variants",
        "machine": _common.machine(),
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
    }
    if args.what in ("flops", "all"):
        report["flops"] = flops_mode()
    if args.what in ("alignment", "all"):
        report["alignment"] = alignment_mode([0.0, 0.03, 0.1, 0.3, 0.6, 0.97])
    if args.what in ("time", "all"):
        report["time"] = time_mode(args)
    print(json.dumps(report, indent=2))
    if args.out:
        args.out.write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
