"""The ``meshtex`` command line. Subcommands import what they need when they run."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from cli.jobs import add_job_commands, add_server_options
from cli.params import add_param_options, pairs, param_values
from cli.progress import ProgressBar
from engine.params import SCHEDULERS, ImagesParams, TextureParams
from service.domain.schemas import TextureJobParams

MESH_FORMATS = "OBJ (+MTL), a .zip bundle, GLB/glTF, PLY, STL or OFF"


def _progress(stage: str, step: int, total: int) -> None:
    print(f"[{step}/{total}] {stage}", file=sys.stderr, flush=True)


def cmd_rebake(args: argparse.Namespace) -> int:
    from engine.io.mesh import load_mesh
    from engine.meshdata import MeshLimits

    source = load_mesh(args.source, limits=MeshLimits(max_faces=args.max_faces))
    if args.texture:
        import numpy as np
        from PIL import Image

        if not source.has_complete_uv:
            raise SystemExit("error [no_uv]: --texture needs a mesh with UVs")
        source = source.with_texture(np.asarray(Image.open(args.texture).convert("RGBA")))
    return _rebake_and_write(source, args)


def _rebake_and_write(source, args: argparse.Namespace) -> int:
    from engine.geometry.raster import GLContext
    from engine.io.png import atomic_write, png_bytes
    from engine.pipeline.rebake import RebakeOptions, comparison_image, rebake, write_outputs

    glctx = GLContext.create()
    opts = RebakeOptions(
        uv=args.uv,
        views=args.views,
        camera_layout=args.camera_layout,
        angles=args.angles,
        resolution=args.resolution,
        texture_size=args.texture_size,
    )
    start = time.perf_counter()
    result = rebake(glctx, source, opts, progress=_progress)
    metrics = write_outputs(glctx, result, args.out)
    atomic_write(Path(args.out) / "compare.png", png_bytes(comparison_image(result)))
    summary = {
        "out": str(args.out),
        "psnr_db": round(metrics["psnr_db"], 2),
        "coverage": round(metrics["coverage"], 4),
        "uv": metrics["uv"]["mode"],
        "seconds": round(time.perf_counter() - start, 2),
    }
    print(json.dumps(summary))
    return 0


def _backend(args: argparse.Namespace, scheduler: str):
    """The texturing backend ``--model`` names (``oracle:PATH``: its reference read, with the
    ``--oracle-*`` options)."""
    from engine.backends import deterministic_cuda
    from engine.backends.loading import load_backend
    from engine.pipeline.job import read_reference

    deterministic_cuda(args.device)
    return load_backend(
        args.model,
        device=args.device,
        model_path=args.model_path,
        scheduler=scheduler,
        reference=read_reference(args.model, args.oracle_texture),
        options={
            "color_shift": args.oracle_shift,
            "offset_px": args.oracle_offset,
            "scale_factor": args.oracle_scale,
            "perturb": args.oracle_perturb,
        },
    )


MAX_REFERENCE_FILE = 64 * 2**20  # bytes of one reference image file the CLI reads


def read_reference_files(params: TextureParams) -> dict[str, bytes]:
    """The files ``--reference`` names, by the name each was given (checked for size before reading)."""
    from engine.errors import EngineError

    files = {}
    for ref in params.references or ():
        path = Path(ref.image)
        if not path.is_file():
            raise EngineError(f"reference image {ref.image!r} is not a file", code="reference_missing")
        if path.stat().st_size > MAX_REFERENCE_FILE:
            raise EngineError(
                f"reference image {ref.image!r} is over {MAX_REFERENCE_FILE} bytes", code="image_too_large"
            )
        files[ref.image] = path.read_bytes()
    return files


def cmd_texture(args: argparse.Namespace) -> int:
    from engine.costs import texture_size_advice
    from engine.geometry.raster import GLContext
    from engine.io.mesh import load_mesh
    from engine.meshdata import MeshLimits
    from engine.pipeline.context import JobContext
    from engine.pipeline.job import run_texture_job

    params = TextureParams(**param_values(args, TextureParams))
    advice = texture_size_advice(params)
    if advice is not None:
        print(f"warning [{advice['code']}]: {advice['message']}", file=sys.stderr)
    mesh = load_mesh(args.mesh, limits=MeshLimits(max_faces=args.max_faces))
    references = read_reference_files(params)
    glctx = GLContext.create(device=args.device)
    if not glctx.on_requested_gpu:
        print(
            f"warning: rendering on a CPU rasterizer ({glctx.renderer}) while the model runs on "
            f"{args.device}: install the NVIDIA driver's EGL library",
            file=sys.stderr,
        )
    backend = _backend(args, params.scheduler)
    bar = ProgressBar()
    start = time.perf_counter()
    try:
        job = JobContext.create(backend, glctx, params, memory_budget=args.memory_budget, progress=bar)
        result, _ = run_texture_job(
            mesh, job, out_dir=args.out, mesh_name=Path(args.mesh).name, references=references
        )
    finally:
        bar.close()
    m = result.metrics
    print(
        json.dumps(
            {
                "out": str(args.out),
                "coverage": round(m["coverage"], 4),
                "cross_view_spread": round(m["cross_view_spread"], 4),
                "seam": round(m["seam"], 4),
                "reprojection_psnr_db": round(m["reprojection_psnr_db"], 2),
                "seconds": round(time.perf_counter() - start, 2),
            }
        )
    )
    return 0


def cmd_images(args: argparse.Namespace) -> int:
    from engine.backends import deterministic_cuda
    from engine.backends.loading import load_images_backend
    from engine.geometry.render import tensor_to_image
    from engine.io.png import atomic_write, png_bytes
    from engine.pipeline.images_job import read_mask, run_images_job

    params = ImagesParams(**param_values(args, ImagesParams))
    if args.mask is not None and args.center_crop is not None:
        raise ValueError("give --mask or --center-crop, not both")
    mask = None if args.mask is None else read_mask(args.mask, params.resolution)
    deterministic_cuda(args.device)
    backend, warnings = load_images_backend(
        args.model,
        device=args.device,
        model_path=args.model_path,
        t2i_model_path=args.t2i_model_path,
        scheduler=args.scheduler,
    )
    for warning in warnings:
        print(f"warning: {warning}", file=sys.stderr)
    bar = ProgressBar()
    try:
        job = run_images_job(
            backend,
            params,
            out_dir=args.out,
            mask=mask,
            memory_budget=args.memory_budget,
            progress=bar,
            manifest={"warnings": warnings},
        )
    finally:
        bar.close()
    for i, image in enumerate(job.images):  # beside the job's grid, each image alone
        atomic_write(Path(args.out) / f"image_{i:02d}.png", png_bytes(tensor_to_image(image)))
    summary = {"out": str(args.out), "images": len(job.images), "model": backend.name, "warnings": warnings}
    print(json.dumps(summary))
    return 0


def _add_model_options(p: argparse.ArgumentParser, *, scheduler: bool = True) -> None:
    from engine.registry import BACKENDS, auto_candidates

    # the first choice of "auto" (the real model); a backend that paints a reference takes NAME:MESH
    choices = [f"{n}:REFERENCE_MESH" if spec.reference else n for n, spec in BACKENDS.items()]
    p.add_argument("--model", default=auto_candidates()[0].name, help=" | ".join(choices))
    p.add_argument(
        "--model-path",
        default=None,
        help="local SD2-depth directory (else MESHTEX_MODEL_PATH or the HF cache)",
    )
    p.add_argument(
        "--t2i-model-path",
        default=None,
        help="images: local SD 2.1 base directory (else MESHTEX_T2I_MODEL_PATH or the HF cache)",
    )
    p.add_argument("--device", default="cuda" if _has_cuda() else "cpu")
    p.add_argument(
        "--memory-budget",
        type=_memory_arg,
        default=os.environ.get("MESHTEX_MEMORY_BUDGET", "auto"),
        help="the peak the job may take this process's memory on --device to, the model included: "
        "bytes or a size (12GiB, 8G); auto (default, or MESHTEX_MEMORY_BUDGET): 11 GiB on CUDA, 3 GiB "
        "on the CPU",
    )
    if scheduler:  # texture takes it from its parameters
        p.add_argument("--scheduler", default="ddim", choices=list(SCHEDULERS))
    p.add_argument("--oracle-shift", type=float, default=0.0, help="oracle: per-view colour shift (std)")
    p.add_argument("--oracle-offset", type=int, default=0, help="oracle: per-view pixel offset (max)")
    p.add_argument("--oracle-scale", type=int, default=1, choices=[1, 2], help="oracle: VAE scale factor")
    p.add_argument("--oracle-texture", default=None, help="oracle: attach this image to the reference mesh")
    p.add_argument("--oracle-perturb", default="targets", choices=["targets", "decoder"])


def _memory_arg(text: str) -> str:
    from engine.params import parse_memory

    try:
        parse_memory(text, "--memory-budget")
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def _has_cuda() -> bool:
    import importlib.util

    if importlib.util.find_spec("torch") is None:
        return False
    import torch

    return torch.cuda.is_available()


def cmd_render(args: argparse.Namespace) -> int:
    import numpy as np
    from PIL import Image

    from engine.geometry.cameras import make_cameras
    from engine.geometry.raster import GLContext
    from engine.geometry.render import grid, render_textured
    from engine.io.mesh import load_mesh
    from engine.io.png import atomic_write, png_bytes
    from engine.meshdata import MeshLimits

    mesh = load_mesh(args.mesh, limits=MeshLimits(max_faces=args.max_faces))
    if args.texture:
        mesh = mesh.with_texture(np.asarray(Image.open(args.texture).convert("RGBA")))
    if args.turntable:
        cams = make_cameras(
            layout="list",
            angles=[(i * 360.0 / args.turntable, args.elevation) for i in range(args.turntable)],
        )
        columns = args.turntable
    else:
        cams = make_cameras(args.views, args.camera_layout, angles=args.angles)
        columns = None
    images = render_textured(GLContext.create(), mesh, cams, args.resolution, lit=not args.unlit)
    atomic_write(args.out, png_bytes(grid(images, columns=columns)))
    print(json.dumps({"out": str(args.out), "views": [c.label for c in cams]}))
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from engine.io.samples import torus

    return _rebake_and_write(torus(), args)


def cmd_sample(args: argparse.Namespace) -> int:
    import numpy as np

    from engine.io.glb import mesh_glb_bytes
    from engine.io.png import atomic_write
    from engine.io.samples import torus

    mesh = torus()
    image = mesh.materials[0].image
    atomic_write(args.out, mesh_glb_bytes(mesh, np.asarray(image)[..., :3]))
    print(args.out)
    return 0


def cmd_serve(args: argparse.Namespace) -> int:
    import logging

    from cli.serve import serve
    from service.domain.settings import Settings

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    settings = Settings()
    serve(settings, host=args.host, port=args.port, device=args.device, access_log=args.access_log)
    return 0


def worker_queues(settings, spec: str | None) -> tuple[str, ...] | None:
    """``--queues gpu,prep`` as RQ queue names (None: the worker's default)."""
    if spec is None:
        return None
    names = [s.strip() for s in spec.split(",") if s.strip()]
    if not names or any(n not in ("gpu", "prep") for n in names) or len(set(names)) != len(names):
        raise ValueError(f"--queues takes gpu, prep or gpu,prep, got {spec!r}")
    if "prep" in names and not settings.prep_queue_name:
        raise ValueError("--queues prep needs MESHTEX_PREP_QUEUE_NAME (the preparation queue's name)")
    return tuple(settings.queue_name if n == "gpu" else settings.prep_queue_name for n in names)


def cmd_worker(args: argparse.Namespace) -> int:
    import logging
    import signal
    import threading

    import redis as redis_lib

    from service.domain.settings import Settings
    from worker import context, runner

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    settings = Settings()
    if settings.embedded:
        raise ValueError(
            "meshtex worker needs MESHTEX_REDIS_URL (embedded mode runs its worker inside serve)"
        )
    stop = threading.Event()

    def on_term(signum, frame) -> None:
        # finish the running job, or requeue it once the grace period is over
        stop.set()
        import time as _t

        for ctx in context.contexts():
            ctx.shutdown_deadline = _t.time() + settings.shutdown_grace_s

    queues = worker_queues(settings, args.queues)
    signal.signal(signal.SIGTERM, on_term)
    signal.signal(signal.SIGINT, on_term)
    done = runner.run_worker(
        settings,
        redis_lib.Redis.from_url(settings.redis_url),
        stop=stop,
        max_jobs=args.max_jobs,
        device=args.device,
        name=args.name,
        queues=queues,
    )
    print(json.dumps({"jobs": done}))
    return 0


def cmd_openapi(args: argparse.Namespace) -> int:
    from service.api.openapi import openapi_yaml

    sys.stdout.write(openapi_yaml())
    return 0


def cmd_webhook_secret(args: argparse.Namespace) -> int:
    from service.domain.webhooks import new_secret

    print(new_secret())
    return 0


def cmd_hash_key(args: argparse.Namespace) -> int:
    from service.domain.settings import hash_key

    print(hash_key(args.key))
    return 0


def cmd_submit(args: argparse.Namespace) -> int:
    from cli.batch import expand, run_batch
    from cli.client import submit

    one = args.mesh[0] if len(args.mesh) == 1 else None
    if one is not None and not Path(one).is_dir() and not any(c in one for c in "*?["):
        return submit(args)
    return run_batch(args, expand(args.mesh))


def _add_rebake_options(p: argparse.ArgumentParser, default_uv: str = "keep") -> None:
    p.add_argument("--out", required=True, type=Path, help="output directory")
    p.add_argument("--uv", choices=["keep", "unwrap", "auto"], default=default_uv)
    p.add_argument("--views", type=int, default=8)
    p.add_argument("--camera-layout", choices=["sphere", "hemisphere", "ring", "list"], default="sphere")
    p.add_argument("--angles", type=pairs, default=None, help="for --camera-layout list: 'az,el;az,el;...'")
    p.add_argument("--resolution", type=int, default=512)
    p.add_argument("--texture-size", type=int, default=1024)


def build_parser() -> argparse.ArgumentParser:
    """The ``meshtex`` parser: the engine's commands, then the service's."""
    parser = argparse.ArgumentParser(prog="meshtex", description="Text-to-texture for existing 3D meshes.")
    sub = parser.add_subparsers(dest="command", required=True)
    _add_engine_commands(sub)
    _add_service_commands(sub)
    return parser


def _add_engine_commands(sub) -> None:
    """The commands that run the engine in this process: rebake, render, demo, texture, images, sample."""
    p = sub.add_parser("rebake", help="render a textured mesh from the views and bake it onto UVs")
    p.add_argument("source", type=Path, help="textured mesh: OBJ(+MTL), .zip bundle, GLB/glTF, PLY, STL, OFF")
    p.add_argument("--texture", type=Path, default=None, help="attach this image as the source's texture")
    p.add_argument("--max-faces", type=int, default=500_000)
    _add_rebake_options(p)
    p.set_defaults(func=cmd_rebake)

    p = sub.add_parser("render", help="render a textured mesh from cameras into one PNG (grid or turntable)")
    p.add_argument("mesh", type=Path)
    p.add_argument("--out", required=True, type=Path, help="PNG to write")
    p.add_argument("--texture", type=Path, default=None, help="attach this image as the mesh's texture")
    p.add_argument("--views", type=int, default=8)
    p.add_argument("--camera-layout", choices=["sphere", "hemisphere", "ring", "list"], default="sphere")
    p.add_argument("--angles", type=pairs, default=None, help="for --camera-layout list: 'az,el;az,el;...'")
    p.add_argument("--turntable", type=int, default=0, help="N views around +Y in one row instead")
    p.add_argument("--elevation", type=float, default=20.0, help="turntable elevation in degrees")
    p.add_argument("--resolution", type=int, default=384)
    p.add_argument("--unlit", action="store_true", help="base colour only, no headlight shading")
    p.add_argument("--max-faces", type=int, default=500_000)
    p.set_defaults(func=cmd_render)

    p = sub.add_parser("demo", help="rebake the generated sample mesh (a textured torus) onto a new atlas")
    _add_rebake_options(p, default_uv="unwrap")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("texture", help="texture a mesh from a prompt (the paper's pipeline)")
    p.add_argument("mesh", type=Path)
    p.add_argument("--out", required=True, type=Path)
    add_param_options(p, TextureParams)
    p.add_argument("--max-faces", type=int, default=500_000)
    _add_model_options(p, scheduler=False)
    p.set_defaults(func=cmd_texture)

    p = sub.add_parser("images", help="consistent 2D diffusion (Alg. 1): N prompts, one agreeing region")
    add_param_options(p, ImagesParams, flags={"prompts": "--prompt"})
    p.add_argument("--mask", type=Path, default=None, help="white = shared region")
    p.add_argument("--out", required=True, type=Path)
    _add_model_options(p)
    p.set_defaults(func=cmd_images)

    p = sub.add_parser("sample", help="write the generated sample mesh as a textured GLB")
    p.add_argument("out", type=Path)
    p.set_defaults(func=cmd_sample)


def _add_service_commands(sub) -> None:
    """The service's commands: serve, worker, submit and the job commands, openapi, the key helpers."""
    p = sub.add_parser(
        "serve", help="run the HTTP API (embedded: with a preparation and a model thread, no Redis needed)"
    )
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--device", default=None, help="embedded worker device (default: MESHTEX_DEVICE or auto)")
    p.add_argument(
        "--access-log", action="store_true", help="log every request (off: Prometheus counts them)"
    )
    p.set_defaults(func=cmd_serve)

    p = sub.add_parser("worker", help="run a worker on MESHTEX_REDIS_URL's queues")
    p.add_argument("--device", default=None, help="cuda, cuda:1, cpu (default: MESHTEX_DEVICE or auto)")
    p.add_argument(
        "--queues",
        default=None,
        help="the queues to serve, in the order taken: gpu (model work), prep (a texture job's CPU "
        "preparation, with MESHTEX_PREP_QUEUE_NAME set; no model is loaded when it is the only one) or "
        "gpu,prep (default: gpu, plus prep with MESHTEX_GPU_PREPARES_WHEN_IDLE=1)",
    )
    p.add_argument("--max-jobs", type=int, default=None, help="exit after this many jobs (recycle)")
    p.add_argument("--name", default=None)
    p.set_defaults(func=cmd_worker)

    p = sub.add_parser("submit", help="post a job to a server, follow its progress, download the results")
    p.add_argument(
        "mesh",
        nargs="+",
        help=f"the mesh to texture ({MESH_FORMATS}); several paths, a folder or a glob make a batch",
    )
    add_param_options(p, TextureJobParams)
    add_server_options(p)
    p.add_argument("--params", default="{}", help="job parameters as JSON (the options above win)")
    p.add_argument("--wait", action="store_true", help="follow the job and download its artifacts")
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help="with --wait: the folder for the job's files (default: out/JOB_ID); one job's files a folder."
        " A batch: the folder of a folder per mesh and batch.json (default: out)",
    )
    p.add_argument("--concurrency", type=int, default=2, help="a batch's jobs in flight at once")
    p.add_argument("--manifest", type=Path, default=None, help="a batch's manifest (default: OUT/batch.json)")
    p.add_argument(
        "--retry-failed", action="store_true", help="a re-run batch submits its failed meshes again"
    )
    p.set_defaults(func=cmd_submit)
    add_job_commands(sub)

    p = sub.add_parser("openapi", help="print the API's OpenAPI document (YAML)")
    p.set_defaults(func=cmd_openapi)

    p = sub.add_parser("hash-key", help="print the sha256 of an API key, for MESHTEX_API_KEYS")
    p.add_argument("key")
    p.set_defaults(func=cmd_hash_key)

    p = sub.add_parser("webhook-secret", help="print a new whsec_ signing secret, for MESHTEX_WEBHOOK_SECRET")
    p.set_defaults(func=cmd_webhook_secret)


def main(argv: list[str] | None = None) -> int:
    from engine.errors import EngineError

    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except EngineError as exc:
        print(f"error [{exc.code}]: {exc.message}", file=sys.stderr)
        return 2
    except ValueError as exc:
        print(f"error [invalid_parameter]: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
