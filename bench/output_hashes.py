"""The sha256 of every output of four fixed texture jobs, to show that a restructure changed no bit.

Each job runs ``meshtex texture`` in a child process with this checkout's code (``PYTHONPATH``). The
jobs: Spot with ``tiny`` and ``--uv unwrap``; Spot with the oracle on itself and 2 fill views; the milk
truck with ``--materials truck`` and two coupled looks with DDIM ``eta``; face.obj (40k faces) with two
independent looks and a fill view. Every format is written. PNGs and GLBs are hashed whole; a zip or
USDZ member by member, since their timestamps differ from run to run. metrics.json and manifest.json
(timings) are left out.

Run it in two checkouts and compare the lists:
``.venv/bin/python bench/output_hashes.py > after.txt``;
``PYTHONPATH=OTHER .venv/bin/python OTHER/bench/output_hashes.py > before.txt``;
``diff before.txt after.txt``.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path

import _common

SHARED = _common.ROOT.parent / "shared" / "meshes"
SMALL = ["--steps", "3", "--resolution", "128", "--texture-size", "512", "--invert-steps", "2"]
EVERY = ["--outputs", "glb,zip,png,usdz"]


def jobs(meshes: Path) -> dict[str, list[str]]:
    spot = str(meshes / "spot" / "spot_triangulated.obj")
    return {
        "tiny_spot": [spot, "--prompt", "a cow", "--model", "tiny", "--views", "4", "--seed", "7"]
        + ["--uv", "unwrap", *SMALL, *EVERY],
        "oracle_spot": [spot, "--prompt", "a cow", "--model", f"oracle:{spot}", "--scheduler", "ddim"]
        + ["--views", "3", "--fill-views", "2", "--seed", "3", "--oracle-shift", "0.05", *SMALL],
        "truck": [str(meshes / "milk_truck" / "CesiumMilkTruck.glb"), "--variant", "red=a red truck"]
        + ["--variant", "blue=a blue truck", "--variant-alpha", "0.2", "--eta", "0.5"]
        + ["--materials", "truck", "--model", "tiny", "--views", "4", "--seed", "11", *SMALL, *EVERY],
        "face": [str(meshes / "face" / "face.obj"), "--variant", "a=a face", "--variant", "b=a mask"]
        + ["--variant-alpha", "0", "--model", "tiny", "--views", "3", "--fill-views", "1", "--seed", "5"]
        + [*SMALL, *EVERY],
    }


def hashes(root: Path) -> list[str]:
    lines = []
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        if path.name in ("metrics.json", "manifest.json"):
            continue
        rel = path.relative_to(root)
        if path.suffix in (".zip", ".usdz"):
            with zipfile.ZipFile(path) as z:
                lines += [
                    f"{hashlib.sha256(z.read(i)).hexdigest()[:16]} {rel}!{i.filename}" for i in z.infolist()
                ]
        else:
            lines.append(f"{hashlib.sha256(path.read_bytes()).hexdigest()[:16]} {rel}")
    return lines


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--meshes", type=Path, default=SHARED)
    args = ap.parse_args()
    env = {**os.environ, "PYTHONPATH": str(_common.ROOT)}
    with tempfile.TemporaryDirectory() as tmp:
        for name, argv in jobs(args.meshes).items():
            out = Path(tmp) / name
            cmd = [sys.executable, "-m", "cli.main", "texture", *argv, "--out", str(out)]
            subprocess.run(cmd, env=env, check=True, capture_output=True)
        print("\n".join(hashes(Path(tmp))))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
