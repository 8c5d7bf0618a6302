"""End-to-end seconds and peak GPU memory of texturing jobs with the FULL-SIZE Stable Diffusion 2 depth
architecture (UNet, VAE, 23-layer OpenCLIP-H-sized text encoder) with random weights and epsilon
prediction, as SD2-depth: the same FLOPs and memory as the real model, no download. The output is
noise; this is a timing and memory benchmark only.

It runs what a worker runs: the worker's settings (``MESHTEX_*``) give the deterministic CUDA kernels
(``MESHTEX_DETERMINISTIC``, on by default) and the job's memory budget (``MESHTEX_MEMORY_BUDGET``, auto:
11 GiB on CUDA), each job gets its own scheduler, and ``view_chunk`` is auto unless ``--view-chunk``
is given. The inversion's early stop is off (``invert_tol`` 0), so every run does its preset's full
step count (``inversion.steps_run`` is reported and checked).

Runs (``--runs``, default ``standard:8,standard:16,draft,standard:8@40GiB``: QUALITY[:VIEWS][@BUDGET]),
each after one warm-up job, on a mesh that needs fill views (``--mesh``; auto: the milk truck from
``../shared/meshes`` when it is there, else the generated cup, whose inside the sphere of views sees
little), so that ``standard``'s figure includes the fill's extra diffusion pass:
- ``standard:8``, the paper's defaults (8 views, 50 DDIM steps, 512, texture 1024, SH order 1, alpha 0.9,
  GAN inversion 40 steps at a 512 texture). Target on one H100: <= 30 s end to end (aim: 15 s) and
  <= 12 GiB peak (``max_memory_allocated``). The paper reports about 5 minutes on an RTX 3090.
- ``standard:16``, 16 views: must fit in 16 GiB.
- ``draft``: the draft preset, <= 3 s.
- ``standard:8@40GiB``: the paper's defaults under a 40 GiB budget instead of the worker's (auto: 11
  GiB, which makes the inversion checkpoint its decoder): what a larger budget buys on a large card.

The JSON report (``--out``) is written again after every run, so a run cut short keeps what ended.

The GPU is synchronized before and after each run only (``--sync-progress`` also syncs at every
progress report, which costs the CPU/GPU overlap a production job has). A CUDA run whose rendering
fell back to a CPU rasterizer (no NVIDIA EGL device) reports no GPU figures and exits non-zero.

``--smoke`` exercises the same code path on the CPU with scaled-down widths, 2 steps, resolution 128 and
1 inversion step (seconds, not a measurement); the test suite runs it.

Usage (GPU host):  python bench/gpu_sd2_full.py [--device cuda] [--runs standard:8,standard:16,draft]
Smoke (here):      .venv/bin/python bench/gpu_sd2_full.py --smoke
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from _common import machine

# run name -> (seconds, GiB) targets on one H100
TARGETS = {"standard:8": (30.0, 12.0), "standard:16": (None, 16.0), "draft": (3.0, None)}
TRUCK = "../shared/meshes/milk_truck/CesiumMilkTruck.glb"  # beside the checkout, where it is


def run_params(name: str, smoke: bool, args):
    """The TextureParams of a run named QUALITY[:VIEWS][@BUDGET]."""
    from engine.params import TextureParams

    quality, _, views = name.partition("@")[0].partition(":")
    kw: dict = {"quality": quality, "view_chunk": args.view_chunk, "invert_tol": 0.0}
    if views:
        kw["views"] = int(views)
    if smoke:
        kw.update(steps=2, resolution=128, texture_size=512, invert_steps=1, invert_texture_size=128)
    return TextureParams(prompt="a glazed ceramic donut", **kw)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--smoke", action="store_true", help="tiny sizes on the CPU: exercise the code path only")
    ap.add_argument("--device", default=None, help="default cuda (cpu with --smoke)")
    ap.add_argument("--dtype", choices=("float16", "bfloat16", "float32"), default=None)
    ap.add_argument(
        "--runs", default="standard:8,standard:16,draft,standard:8@40GiB", help="QUALITY[:VIEWS][@BUDGET],..."
    )
    ap.add_argument(
        "--mesh", default="auto", help="a mesh file; auto: the milk truck when present, else a cup"
    )
    ap.add_argument("--view-chunk", default="auto", type=lambda t: t if t == "auto" else int(t))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-warmup", action="store_true")
    ap.add_argument(
        "--sync-progress", action="store_true", help="synchronize the GPU at every progress report"
    )
    ap.add_argument("--out", default=None, help="also write the JSON report here")
    args = ap.parse_args()

    import torch

    from engine.backends import deterministic_cuda
    from engine.backends.schedulers import make_scheduler
    from engine.backends.tiny import sd2_depth_architecture
    from engine.chunks import MemoryBudget
    from engine.geometry.raster import GLContext
    from engine.io.mesh import load_mesh
    from engine.io.samples import cup
    from engine.pipeline.context import JobContext
    from engine.pipeline.texture import STAGES, texture_mesh
    from service.domain.settings import Settings

    settings = Settings()  # the worker's own: MESHTEX_DETERMINISTIC, MESHTEX_MEMORY_BUDGET
    smoke = args.smoke
    device = torch.device(args.device or ("cpu" if smoke else "cuda"))
    cuda = device.type == "cuda"
    if cuda and not torch.cuda.is_available():
        raise SystemExit("no CUDA device: run on a GPU host, or pass --smoke for the CPU code-path check")
    dtype = getattr(torch, args.dtype) if args.dtype else (torch.float16 if cuda else torch.float32)
    deterministic = settings.deterministic and deterministic_cuda(str(device))

    def sync() -> None:
        if cuda:
            torch.cuda.synchronize(device)

    glctx = GLContext.create(device=str(device))  # before the model, as a worker does
    if cuda and not glctx.on_requested_gpu:
        glctx.release()
        raise SystemExit(
            f"refusing to report GPU figures: rendering fell back to a CPU rasterizer ({glctx.renderer}); "
            "install the NVIDIA driver's EGL library (libEGL_nvidia) on this host"
        )
    sync()
    t0 = time.perf_counter()
    backend, n_params = sd2_depth_architecture(
        "smoke" if smoke else "full", seed=args.seed, device=device, dtype=dtype
    )
    sync()
    build_s = time.perf_counter() - t0
    weights_gib = torch.cuda.memory_allocated(device) / 2**30 if cuda else None

    from pathlib import Path

    truck = Path(__file__).resolve().parents[1] / TRUCK
    mesh_path = {"auto": str(truck) if truck.is_file() else None, "cup": None}.get(args.mesh, args.mesh)
    mesh = load_mesh(mesh_path) if mesh_path else cup()
    gpu = torch.cuda.get_device_name(device) if cuda else None
    dtype_name = str(dtype).replace("torch.", "")
    budget_setting = settings.memory_budget
    print(f"# gpu_sd2_full{' (smoke)' if smoke else ''} on {gpu or device}, {dtype_name}")
    print(f"GL renderer: {glctx.renderer} (EGL device {glctx.device_index})")
    print("parameters: " + ", ".join(f"{k} {v / 1e6:.1f}M" for k, v in n_params.items()))
    weights = "" if weights_gib is None else f", weights {weights_gib:.2f} GiB"
    print(f"model build: {build_s:.2f} s{weights}; deterministic kernels: {deterministic}")
    print(f"memory budget: {budget_setting}")
    progress = (lambda *_: sync()) if args.sync_progress else None

    def job(params, budget: str | None = None):
        backend.scheduler = make_scheduler(params.scheduler, backend.scheduler.config)  # as the worker
        memory = MemoryBudget.for_device(device, budget or budget_setting)
        return texture_mesh(mesh, JobContext(backend, glctx, params, memory=memory, progress=progress))

    runs: list[dict] = []
    failures: list[str] = []

    def write_report() -> str:
        """The report as it stands (written to ``--out`` after every run: a cut run keeps the rest)."""
        report = {
            "benchmark": "gpu_sd2_full",
            "smoke": smoke,
            "machine": machine(),
            "gpu": gpu,
            "gl_renderer": glctx.renderer,
            "device": str(device),
            "dtype": dtype_name,
            "deterministic": deterministic,
            "memory_budget": budget_setting,
            "mesh": {"name": mesh.name, "file": mesh_path, "faces": int(mesh.num_faces)},
            "sync_progress": args.sync_progress,
            "parameters": n_params,
            "build_s": round(build_s, 3),
            "weights_gib": weights_gib,
            "runs": runs,
            "failures": failures,
        }
        text = json.dumps(report, indent=2, default=str)
        if args.out:
            with open(args.out, "w") as fh:
                fh.write(text + "\n")
        return text

    write_report()
    try:
        if not args.no_warmup:
            warm = run_params(args.runs.split(",")[0], smoke, args)
            warm = warm.model_copy(update={"steps": 2, "invert_steps": min(2, warm.invert_steps)})
            sync()
            t0 = time.perf_counter()
            job(warm)
            sync()
            print(f"warm-up job: {time.perf_counter() - t0:.2f} s")
        for name in args.runs.split(","):
            params = run_params(name, smoke, args)
            if cuda:
                torch.cuda.empty_cache()
            sync()
            t0 = time.perf_counter()
            budget = name.partition("@")[2] or None
            result = job(params, budget)
            sync()
            wall_s = time.perf_counter() - t0
            memory = result.metrics["memory"]
            peak = memory["peak_bytes"] / 2**30 if cuda else None
            steps_run = result.metrics["inversion"]["steps_run"]
            if params.invert and steps_run != params.invert_steps:
                failures.append(f"{name}: the inversion ran {steps_run} of {params.invert_steps} steps")
            target_s, target_gib = TARGETS.get(name, (None, None))  # a run under its own budget: none
            checks = []
            if not smoke and cuda:
                if target_s is not None:
                    cmp = "<=" if wall_s <= target_s else ">"
                    checks.append(f"{wall_s:.1f} s {cmp} {target_s:.0f} s")
                if target_gib is not None:
                    cmp = "<=" if peak <= target_gib else ">"
                    checks.append(f"{peak:.2f} GiB {cmp} {target_gib:.0f} GiB")
            ok = all("<=" in c for c in checks)
            verdict = "n/a (smoke or not CUDA)"
            if checks:
                verdict = f"{'pass' if ok else 'FAIL'}: {', '.join(checks)}"
            runs.append(
                {
                    "run": name,
                    "params": params.model_dump(mode="json"),
                    "latent_texture_size": result.latent_texture_size,
                    "inversion": result.metrics["inversion"],
                    "memory": memory,
                    "seconds": {s: round(result.timings.get(s, 0.0), 3) for s in STAGES},
                    "wall_s": round(wall_s, 3),
                    "diffusion_ms_per_step": round(1000 * result.timings["diffuse"] / params.steps, 1),
                    # the fill stage (standard: on by default): its views, coverage and seconds by part
                    "fill": {
                        "views": len(result.fill_cameras),
                        "visible_coverage": result.metrics["visible_coverage"],
                        "visible_coverage_after_fill": result.metrics["visible_coverage_after_fill"],
                        "seconds": result.metrics["fill"].get("seconds", {}),
                    },
                    "peak_gpu_gib": None if peak is None else round(peak, 3),
                    "memory_budget": budget or budget_setting,
                    "verdict": verdict,
                }
            )
            write_report()
    finally:
        glctx.release()

    print(f"{'run':<13}" + "".join(f"{s:>10}" for s in STAGES) + f"{'wall':>9}{'peak GiB':>10}  verdict")
    for r in runs:
        peak = "-" if r["peak_gpu_gib"] is None else f"{r['peak_gpu_gib']:.2f}"
        row = "".join(f"{r['seconds'][s]:>10.2f}" for s in STAGES)
        print(f"{r['run']:<13}{row}{r['wall_s']:>9.2f}{peak:>10}  {r['verdict']}")
    print(write_report())
    if failures:
        print("\n".join(failures), file=sys.stderr)
        raise SystemExit(1)


if __name__ == "__main__":
    main()
