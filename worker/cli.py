"""The ``meshtex`` command line. Subcommands import what they need when they run."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def _angles(text: str) -> list[tuple[float, float]]:
    """ "az,el;az,el" -> [(az, el), ...]."""
    try:
        pairs = [tuple(float(x) for x in item.split(",")) for item in text.split(";") if item.strip()]
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"angles must look like '0,0;90,30', got {text!r}") from exc
    if not pairs or any(len(p) != 2 for p in pairs):
        raise argparse.ArgumentTypeError(f"angles must look like '0,0;90,30', got {text!r}")
    return pairs  # type: ignore[return-value]


def _progress(stage: str, step: int, total: int) -> None:
    print(f"[{step}/{total}] {stage}", file=sys.stderr, flush=True)


def cmd_rebake(args: argparse.Namespace) -> int:
    from engine.mesh import MeshLimits, load_mesh

    source = load_mesh(args.source, limits=MeshLimits(max_faces=args.max_faces))
    if args.texture:
        import numpy as np
        from PIL import Image

        if not source.has_complete_uv:
            raise SystemExit("error [no_uv]: --texture needs a mesh with UVs")
        source = source.with_texture(np.asarray(Image.open(args.texture).convert("RGBA")))
    return _rebake_and_write(source, args)


def _rebake_and_write(source, args: argparse.Namespace) -> int:
    from engine.export import atomic_write, png_bytes
    from engine.raster import GLContext
    from engine.rebake import RebakeOptions, comparison_image, rebake, write_outputs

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


def cmd_demo(args: argparse.Namespace) -> int:
    from engine.samples import torus

    return _rebake_and_write(torus(), args)


def cmd_sample(args: argparse.Namespace) -> int:
    import numpy as np

    from engine.export import atomic_write, glb_bytes
    from engine.samples import torus

    mesh = torus()
    image = mesh.materials[0].image
    atomic_write(args.out, glb_bytes(mesh, np.asarray(image)[..., :3]))
    print(args.out)
    return 0


def _add_rebake_options(p: argparse.ArgumentParser, default_uv: str = "keep") -> None:
    p.add_argument("--out", required=True, type=Path, help="output directory")
    p.add_argument("--uv", choices=["keep", "unwrap", "auto"], default=default_uv)
    p.add_argument("--views", type=int, default=8)
    p.add_argument("--camera-layout", choices=["sphere", "hemisphere", "ring", "list"], default="sphere")
    p.add_argument("--angles", type=_angles, default=None, help="for --camera-layout list: 'az,el;az,el;...'")
    p.add_argument("--resolution", type=int, default=512)
    p.add_argument("--texture-size", type=int, default=1024)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="meshtex", description="Text-to-texture for existing 3D meshes.")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("rebake", help="render a textured mesh from the views and bake it onto UVs")
    p.add_argument("source", type=Path, help="textured mesh: OBJ(+MTL), .zip bundle, GLB/glTF, PLY, STL, OFF")
    p.add_argument("--texture", type=Path, default=None, help="attach this image as the source's texture")
    p.add_argument("--max-faces", type=int, default=500_000)
    _add_rebake_options(p)
    p.set_defaults(func=cmd_rebake)

    p = sub.add_parser("demo", help="rebake the generated sample mesh (a textured torus) onto a new atlas")
    _add_rebake_options(p, default_uv="unwrap")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("sample", help="write the generated sample mesh as a textured GLB")
    p.add_argument("out", type=Path)
    p.set_defaults(func=cmd_sample)
    return parser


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
