"""The first GPU run's real-weights job: when SD2-depth resolves offline (``MESHTEX_MODEL_PATH``, else
the Hugging Face cache, with ``HF_HUB_OFFLINE=1``), texture a mesh with it through ``meshtex texture``
and keep its ``views.png``, ``preview.png`` and ``metrics.json`` in ``OUT``; else exit 3 (skipped),
saying where it looked.

    python bench/gpu_real_weights.py OUT [--device cuda] [--quality standard] [--mesh PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

SKIPPED = 3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("out", type=Path)
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--quality", default="standard")
    ap.add_argument("--mesh", default=None, help="a mesh file (default: the generated cup)")
    args = ap.parse_args()
    os.environ["HF_HUB_OFFLINE"] = "1"  # never the network: the weights are on this host, or not
    from engine.backends.sd2 import ModelNotFoundError, find_sd2_depth

    try:
        where = find_sd2_depth(os.environ.get("MESHTEX_MODEL_PATH"))
    except ModelNotFoundError as exc:
        print(f"skipped: SD2-depth does not resolve offline here: {exc.message}")
        sys.exit(SKIPPED)
    args.out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="meshtex-real-") as tmp:
        mesh = args.mesh
        if mesh is None:
            from engine.io.glb import mesh_glb_bytes
            from engine.io.samples import cup

            shape = cup()
            mesh = str(Path(tmp) / "cup.glb")
            Path(mesh).write_bytes(mesh_glb_bytes(shape, shape.materials[0].image[..., :3]))
        cmd = [sys.executable, "-m", "cli.main", "texture", mesh, "--prompt", "a glazed ceramic cup"]
        cmd += ["--model", "sd2-depth", "--quality", args.quality, "--device", args.device]
        cmd += ["--outputs", "png", "--out", str(Path(tmp) / "out")]
        proc = subprocess.run(cmd, env={**os.environ, "HF_HUB_OFFLINE": "1"})
        for name in ("views.png", "preview.png", "metrics.json"):
            if (Path(tmp) / "out" / name).is_file():
                shutil.copy(Path(tmp) / "out" / name, args.out / name)
    summary = {
        "weights": str(where),
        "rc": proc.returncode,
        "kept": sorted(p.name for p in args.out.iterdir()),
    }
    (args.out / "real_weights.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(json.dumps(summary))
    sys.exit(proc.returncode)


if __name__ == "__main__":
    main()
