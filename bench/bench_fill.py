"""Fill views: what they buy and what they cost.

- ``coverage``: ``visible_coverage`` before and after the fill at the ``standard`` preset (the defaults a
  user gets: fill_views auto, fill_target 0.99) on the milk truck, the ogre and the teapot, with the
  oracle backend (the figures are geometry; the backend only has to be cheap), the fill stage's seconds
  by part, and the extra UNet work against the main pass.
- ``agreement``: with ``oracle:REFERENCE``, the share of exterior-visible surface (64 cameras over the
  whole sphere) within 0.1 of the reference: 4 views, 16 views, 4 views + fill (joint and sequential),
  on Spot, the milk truck, the generated torus and a teapot given a procedural texture under a fine
  checker (a blur is visibly wrong on it).
- ``inversion``: the fill inside Alg. 2 (``fill_invert``) against the fill's separate bake, with an
  oracle whose decoder shifts each view's colours (``perturb="decoder"``, what GAN inversion repairs):
  surface agreement of 4 views + fill with and without it, 16 views beside them, and the fill's gap to
  the main views where both paint, before and after its inversion.
- ``flops``: FLOPs of one UNet call (CFG batch of 2) and one VAE decode and encode of the full-size SD2
  depth architecture at 512², counted with ``torch.utils.flop_counter`` on the meta device (no weights,
  no compute), and the extra work of the fill stage at ``standard`` per fill view against the main pass.

``.venv/bin/python bench/bench_fill.py coverage|agreement|inversion|flops|all [--out FILE]``
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import _common
import numpy as np

SHARED = Path(__file__).resolve().parent.parent.parent / "shared" / "meshes"


def detailed_texture(size: int = 1024, cells: int = 24):
    """(size, size, 4) uint8: the procedural test texture under a fine checker, so that a blur over an
    unseen patch is visibly wrong (a smooth texture hides it)."""
    from engine.io.samples import procedural_texture

    img = procedural_texture(size).astype(np.float32)
    y, x = np.mgrid[0:size, 0:size] * cells // size
    checker = ((x + y) % 2).astype(np.float32)[..., None]
    img[..., :3] *= 0.45 + 0.55 * checker
    return np.clip(img + 0.5, 0, 255).astype(np.uint8)


def _mesh(name: str):
    from PIL import Image

    from engine.io.mesh import load_mesh
    from engine.io.samples import torus

    if name == "torus":
        return torus(segments=64, rings=32, texture_size=512)
    if name == "spot":
        mesh = load_mesh(SHARED / "spot" / "spot_triangulated.obj")
        return mesh.with_texture(np.asarray(Image.open(SHARED / "spot" / "spot_texture.png").convert("RGBA")))
    if name == "truck":
        return load_mesh(SHARED / "milk_truck" / "CesiumMilkTruck.glb")
    if name == "ogre":
        return load_mesh(SHARED / "ogre" / "ogre.obj")
    if name in ("teapot", "teapot_textured"):
        mesh = load_mesh(SHARED / "teapot" / "teapot.obj")
        if name == "teapot":
            return mesh
        from engine.geometry.raster import GLContext
        from engine.geometry.uv import prepare_uv

        unwrapped, _ = prepare_uv(mesh, "unwrap", GLContext.create(), texture_size=1024)
        return unwrapped.with_texture(detailed_texture(1024))
    raise ValueError(f"unknown mesh {name!r}")


def coverage(glctx) -> list[dict]:
    from engine.backends.oracle import OracleBackend
    from engine.params import TextureParams
    from engine.pipeline.context import JobContext
    from engine.pipeline.texture import texture_mesh

    rows = []
    for name in ("truck", "ogre", "teapot"):
        mesh = _mesh(name)
        # the oracle needs a reference with colours; an untextured mesh is its own (flat) reference
        for label, extra in (("standard (defaults)", {}), ("standard, fill_views=4", {"fill_views": 4})):
            params = TextureParams(prompt="oracle", quality="standard", **extra)
            t0 = time.perf_counter()
            result = texture_mesh(mesh, JobContext(OracleBackend(mesh), glctx, params))
            wall = time.perf_counter() - t0
            m = result.metrics
            fill = m["fill"]
            main_calls = params.views * params.steps
            row = {
                "mesh": name,
                "run": label,
                "faces": int(mesh.num_faces),
                "visible_coverage": round(m["visible_coverage"], 4),
                "visible_coverage_after_fill": round(m["visible_coverage_after_fill"], 4),
                "coverage": round(m["coverage"], 4),
                "coverage_before_fill": m["coverage_before_fill"] and round(m["coverage_before_fill"], 4),
                "fill_views": len(result.fill_cameras),
                "stopped": fill["stopped"],
                "zoom": [round(1.05 / v["half_extent"], 2) for v in fill["views"]],
                "fill_s": round(result.timings.get("fill", 0.0), 2),
                "fill_parts_s": {k: round(v, 2) for k, v in fill.get("seconds", {}).items()},
                "main_s": round(sum(result.timings[k] for k in ("diffuse", "invert", "bake")), 2),
                "unet_calls_main": main_calls,
                "unet_calls_fill": fill.get("unet_calls", 0),
                "unet_ratio": round(fill.get("unet_calls", 0) / main_calls, 3),
                "wall_s": round(wall, 1),
            }
            rows.append(row)
            print(json.dumps(row), flush=True)
    return rows


def agreement(glctx, meshes: list[str]) -> list[dict]:
    from engine.backends.oracle import OracleBackend
    from engine.params import TextureParams
    from engine.pipeline.context import JobContext
    from engine.pipeline.fill_plan import surface_agreement
    from engine.pipeline.texture import texture_mesh

    base = {"prompt": "oracle", "steps": 10, "resolution": 512, "texture_size": 1024, "invert_steps": 5}
    runs = (
        ("4 views", 4, 0, "joint"),
        ("16 views", 16, 0, "joint"),
        ("4 + fill (joint)", 4, "auto", "joint"),
        ("4 + fill (joint, fill_invert off)", 4, "auto", "joint"),
        ("4 + fill (sequential)", 4, "auto", "sequential"),
    )
    rows = []
    for name in meshes:
        mesh = _mesh(name)
        for label, views, fill, mode in runs:
            params = TextureParams(
                views=views, fill_views=fill, fill_mode=mode, fill_invert="off" not in label, **base
            )
            t0 = time.perf_counter()
            result = texture_mesh(mesh, JobContext(OracleBackend(mesh), glctx, params))
            wall = time.perf_counter() - t0
            row = {
                "mesh": name,
                "run": label,
                "agreement": round(surface_agreement(glctx, result.mesh, result.texture, mesh), 4),
                "visible_coverage": result.metrics["visible_coverage"],
                "visible_coverage_after_fill": result.metrics["visible_coverage_after_fill"],
                "fill_views": len(result.fill_cameras),
                "fill_s": round(result.timings.get("fill", 0.0), 2),
                "wall_s": round(wall, 1),
            }
            rows.append(row)
            print(json.dumps(row), flush=True)
    return rows


def inversion(glctx, meshes: list[str], invert_steps: int) -> list[dict]:
    from engine.backends.oracle import OracleBackend, OracleOptions
    from engine.params import TextureParams
    from engine.pipeline.context import JobContext
    from engine.pipeline.fill_plan import surface_agreement
    from engine.pipeline.texture import texture_mesh

    base = {"prompt": "oracle", "steps": 10, "resolution": 512, "texture_size": 1024}
    runs = (("16 views", 16, 0, True), ("4 + fill, separate bake", 4, "auto", False))
    runs += (("4 + fill, fill in the inversion", 4, "auto", True),)
    rows = []
    for name in meshes:
        mesh = _mesh(name)
        for label, views, fill, inside in runs:
            params = TextureParams(
                views=views, fill_views=fill, fill_invert=inside, invert_steps=invert_steps, **base
            )
            backend = OracleBackend(
                mesh, OracleOptions(color_shift=0.08, offset_px=1, seed=3, perturb="decoder")
            )
            t0 = time.perf_counter()
            result = texture_mesh(mesh, JobContext(backend, glctx, params))
            wall = time.perf_counter() - t0
            groups = result.metrics["fill"].get("inversion", {}).get("groups", [])
            row = {
                "mesh": name,
                "run": label,
                "agreement": round(surface_agreement(glctx, result.mesh, result.texture, mesh), 4),
                "fill_views": len(result.fill_cameras),
                "gap_before": groups and round(groups[0]["gap_before"], 4),
                "gap_after": groups and round(groups[0]["gap_after"], 4),
                "fill_invert_steps": groups and groups[0]["steps_run"],
                "fill_s": round(result.timings.get("fill", 0.0), 2),
                "wall_s": round(wall, 1),
            }
            rows.append(row)
            print(json.dumps(row), flush=True)
    return rows


def flops() -> dict:
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from engine.backends.tiny import sd2_depth_architecture

    backend, _ = sd2_depth_architecture("full", device="meta")
    unet, vae = backend.unet, backend.vae
    latents = torch.zeros(2, 5, 64, 64, device="meta")  # CFG batch: 4 latent + 1 depth channel
    text = torch.zeros(2, 77, 1024, device="meta")
    counts = {}
    with FlopCounterMode(display=False) as fc:
        unet(latents, torch.tensor(500, device="meta"), encoder_hidden_states=text)
    counts["unet_call_cfg"] = fc.get_total_flops()
    with FlopCounterMode(display=False) as fc:
        vae.decode(torch.zeros(1, 4, 64, 64, device="meta"))
    counts["vae_decode"] = fc.get_total_flops()
    with FlopCounterMode(display=False) as fc:
        vae.encode(torch.zeros(1, 3, 512, 512, device="meta"))
    counts["vae_encode"] = fc.get_total_flops()
    steps, views, invert_steps = 50, 8, 40
    main = {
        "unet": views * steps * counts["unet_call_cfg"],
        # two decodes of every view around the inversion, then per step one decode and its backward (~2x)
        "decode": views * (2 + 3 * invert_steps) * counts["vae_decode"],
    }
    per_fill_view = steps * counts["unet_call_cfg"] + counts["vae_decode"] + counts["vae_encode"]
    # with fill_invert (the default): a decode before its inversion and three per step, at half the
    # main inversion's steps (engine/pipeline/fill_plan.py: fill_invert_steps)
    inverted = per_fill_view + (1 + 3 * (invert_steps // 2)) * counts["vae_decode"]
    out = {
        "tflops": {k: round(v / 1e12, 3) for k, v in counts.items()},
        "main_pass_tflops": round(sum(main.values()) / 1e12, 1),
        "main_pass_parts_tflops": {k: round(v / 1e12, 1) for k, v in main.items()},
        "per_fill_view_tflops": round(per_fill_view / 1e12, 2),
        "fill_view_share_of_main": round(per_fill_view / sum(main.values()), 4),
        "per_fill_view_inverted_tflops": round(inverted / 1e12, 2),
        "fill_view_inverted_share_of_main": round(inverted / sum(main.values()), 4),
    }
    print(json.dumps(out), flush=True)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("what", choices=("coverage", "agreement", "inversion", "flops", "all"))
    ap.add_argument("--out", type=Path)
    ap.add_argument("--meshes", default="spot,truck,torus,teapot_textured", help="agreement, inversion")
    ap.add_argument("--invert-steps", type=int, default=20, help="for inversion")
    args = ap.parse_args()
    report: dict = {"machine": _common.machine()}
    if args.what in ("flops", "all"):
        report["flops"] = flops()
    if args.what in ("coverage", "agreement", "inversion", "all"):
        from engine.geometry.raster import GLContext

        glctx = GLContext.create()
        if args.what in ("coverage", "all"):
            report["coverage"] = coverage(glctx)
        if args.what in ("agreement", "all"):
            report["agreement"] = agreement(glctx, args.meshes.split(","))
        if args.what in ("inversion", "all"):
            report["inversion"] = inversion(glctx, args.meshes.split(","), args.invert_steps)
    if args.out:
        args.out.write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
