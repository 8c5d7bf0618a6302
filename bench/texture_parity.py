"""The textures of five small tiny jobs in this checkout against another's: the largest pixel difference
of every texture image in every format, matched by content where a restructure renamed files.

The jobs: a single mesh (Spot, ``--uv unwrap``), a scene (the milk truck), an OBJ with slots (blub's
MTL, ``--uv keep``), looks (Spot with two variants) and a ``materials`` selection (the truck's
``truck``). Each image of an output (the PNGs, the zip's and USDZ's members, the GLB's images) of this
checkout is matched to the other's image of the same name, else to the other's image of the same
size that is closest; the report is each job's largest difference in 1/255.

``.venv/bin/python bench/texture_parity.py --other /tmp/base`` (a ``git worktree`` of the other commit).
"""

from __future__ import annotations

import argparse
import io
import json
import os
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path

import _common
import numpy as np
from PIL import Image

SHARED = _common.ROOT.parent / "shared" / "meshes"
SMALL = ["--steps", "2", "--resolution", "128", "--texture-size", "512", "--invert-steps", "1"]
SMALL += ["--views", "4", "--model", "tiny", "--fill-views", "0", "--outputs", "glb,zip,png,usdz"]


def jobs(meshes: Path) -> dict[str, list[str]]:
    spot = str(meshes / "spot" / "spot_triangulated.obj")
    truck = str(meshes / "milk_truck" / "CesiumMilkTruck.glb")
    return {
        "single": [spot, "--prompt", "a cow", "--uv", "unwrap", "--seed", "7"],
        "scene": [truck, "--prompt", "a truck", "--seed", "3"],
        "obj_slots": [str(meshes / "blub" / "blub_triangulated.obj"), "--prompt", "a fish", "--uv", "keep"],
        "variants": [spot, "--variant", "red=a red cow", "--variant", "blue=a blue cow", "--uv", "unwrap"],
        "materials": [truck, "--prompt", "a truck", "--materials", "truck", "--seed", "5"],
    }


def images(out: Path) -> dict[str, np.ndarray]:
    """{format/name: (H, W, C) uint8} of every texture image the job wrote."""
    found: dict[str, np.ndarray] = {}
    for path in sorted(out.iterdir()):
        if path.suffix == ".png" and path.name.startswith("texture"):
            found[f"png/{path.name}"] = np.asarray(Image.open(path))
        elif path.suffix in (".zip", ".usdz"):
            with zipfile.ZipFile(path) as zf:
                for name in zf.namelist():
                    if name.endswith(".png"):
                        found[f"{path.suffix[1:]}/{name}"] = np.asarray(Image.open(io.BytesIO(zf.read(name))))
        elif path.suffix == ".glb":
            sys.path.insert(0, str(_common.ROOT))
            from engine.io.scene import glb_parts

            doc, blob = glb_parts(path.read_bytes())
            doc = json.loads(doc)
            for i, image in enumerate(doc.get("images") or []):
                view = doc["bufferViews"][image["bufferView"]]
                data = blob[view.get("byteOffset", 0) : view.get("byteOffset", 0) + view["byteLength"]]
                found[f"glb/{image.get('name') or i}"] = np.asarray(Image.open(io.BytesIO(data)))
    return found


def run(root: Path, args: list[str], out: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(root)}
    module = "cli.main" if (root / "cli" / "main.py").exists() else "service.cli.main"
    cmd = [sys.executable, "-m", module, "texture", *args, *SMALL, "--out", str(out)]
    subprocess.run(cmd, check=True, env=env, cwd=root, capture_output=True)


def largest_difference(new: dict, old: dict) -> tuple[int, list[str]]:
    """The largest difference over ``new``'s images, each against its match in ``old``; the unmatched."""
    worst, unmatched = 0, []
    for name, image in new.items():
        fmt = name.split("/")[0]
        candidates = [old[name]] if name in old else [v for k, v in old.items() if k.startswith(fmt)]
        diffs = [
            int(np.abs(image.astype(int) - c.astype(int)).max()) for c in candidates if c.shape == image.shape
        ]
        if not diffs:
            unmatched.append(name)
            continue
        worst = max(worst, min(diffs))
    return worst, unmatched


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--other", type=Path, required=True, help="the other checkout")
    ap.add_argument("--this", type=Path, default=_common.ROOT, help="this checkout (default: the script's)")
    ap.add_argument("--meshes", type=Path, default=SHARED)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        for name, job in jobs(args.meshes).items():
            new, old = Path(tmp) / name / "new", Path(tmp) / name / "old"
            run(args.this.resolve(), job, new)
            run(args.other.resolve(), job, old)
            worst, unmatched = largest_difference(images(new), images(old))
            print(f"{name}: {len(images(new))} images, largest difference {worst}/255, unmatched {unmatched}")


if __name__ == "__main__":
    main()
