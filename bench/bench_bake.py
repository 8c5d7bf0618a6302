"""The bake stage against the texture size: seconds, memory and the budget, on the box, Spot and the
milk truck at 1024², 2048² and 4096², each a whole ``meshtex texture`` process with the ``tiny`` model.

The bake's cost depends on the shapes it gets (views, their resolution, the fill views, the texture
size, the mesh's UVs), not on what the views show, so each job runs the ``standard`` preset (8 views
at 512², the fill views) with one denoising and one inversion step. Per run: the bake's and the
export's seconds from ``metrics.json``, the bake's memory above its start and the process's peak
against the budget (``memory``), the texels in the solve and the chunks the budget gave. ``--budget``
adds runs at 4096² under a smaller budget; ``--before DIR`` runs the same jobs from a checkout of an
earlier commit right after each one (paired, so that the ratio comes from one run of this machine).
Meshes come from ``../shared/meshes`` (the box is the 12-triangle cube); the ones missing are skipped.

Usage: .venv/bin/python bench/bench_bake.py [--sizes 1024,2048,4096] [--budget 1.5GiB]
       [--before /tmp/old-checkout [--before-budget]] [--quality standard] [--meshes box,spot,milk_truck]
"""

from __future__ import annotations

import argparse
import json
import os
import site
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _common import ROOT, machine

SHARED = ROOT.parent / "shared" / "meshes"
MESHES = {
    "box": SHARED / "cube" / "cube.obj",
    "spot": SHARED / "spot" / "spot_triangulated.obj",
    "milk_truck": SHARED / "milk_truck" / "CesiumMilkTruck.glb",
}
TARGET_4096_S = 10.0  # a 4096² bake of a small mesh: seconds, not minutes (docs/benchmarks.md §22)


def run_job(code: Path, mesh: Path, size: int, quality: str, budget: str | None, timeout: float) -> dict:
    """One ``meshtex texture`` process from the checkout ``code``; its bake figures."""
    with tempfile.TemporaryDirectory(prefix="meshtex-bench-bake-") as out:
        cmd = [
            sys.executable,
            "-S",
            "-c",
            "from cli.main import main; raise SystemExit(main())",
            "texture",
            str(mesh),
            "--prompt",
            "a painted box",
            "--model",
            "tiny",
            "--quality",
            quality,
            "--steps",
            "1",
            "--invert-steps",
            "1",
            "--texture-size",
            str(size),
            "--out",
            out,
        ] + (["--memory-budget", budget] if budget else [])
        # -S: no site hooks, so that the checkout ``code`` and not the installed project is imported
        env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(code), *site.getsitepackages()])}
        t0 = time.perf_counter()
        try:
            proc = subprocess.run(cmd, cwd=code, env=env, capture_output=True, text=True, timeout=timeout)
        except subprocess.TimeoutExpired:
            return {"error": f"over {timeout:.0f} s"}
        wall = time.perf_counter() - t0
        if proc.returncode != 0:
            lines = (proc.stderr.strip() or proc.stdout.strip() or "failed").splitlines()
            return {"error": lines[-1][:300], "wall_s": round(wall, 1)}
        metrics = json.loads((Path(out) / "metrics.json").read_text())
    memory = metrics["memory"]
    bake = memory["stages"].get("bake", {})
    return {
        "bake_s": round(metrics["seconds"]["bake"], 2),
        "export_s": round(metrics["seconds"]["export"], 2),
        "wall_s": round(wall, 1),
        "bake_above_start_gib": round(bake["peak_above_start_bytes"] / 2**30, 3) if bake else None,
        "peak_gib": memory["peak_gib"],
        "budget_gib": memory["budget_gib"],
        "within_budget": memory["within_budget"],
        "touched_texels": bake.get("touched_texels"),
        "view_chunk": bake.get("view_chunk"),
        "row_chunk": bake.get("row_chunk"),
        "coverage": round(metrics["coverage"], 4),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="1024,2048,4096")
    ap.add_argument("--quality", default="standard")
    ap.add_argument("--budget", default=None, help="also run 4096² under this budget (e.g. 1.5GiB)")
    ap.add_argument("--before", default=None, help="a checkout of an earlier commit, run after each job")
    ap.add_argument("--before-sizes", default=None, help="the sizes to run --before at (default: all)")
    ap.add_argument("--before-4096", default="box", help="the meshes to run --before at 4096² (minutes each)")
    ap.add_argument("--timeout", type=float, default=900.0)
    ap.add_argument("--meshes", default=",".join(MESHES), help="which of " + ", ".join(MESHES))
    ap.add_argument("--before-budget", action="store_true", help="run --before under --budget too")
    args = ap.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]
    before_sizes = [int(s) for s in args.before_sizes.split(",")] if args.before_sizes else sizes
    rows = []
    for name, path in MESHES.items():
        if name not in args.meshes.split(","):
            continue
        if not path.exists():
            print(f"# {name}: {path} missing, skipped")
            continue
        runs = [(size, None) for size in sizes] + ([(4096, args.budget)] if args.budget else [])
        for size, budget in runs:
            row = {"mesh": name, "texture_size": size, "budget": budget or "auto"}
            row["now"] = run_job(ROOT, path, size, args.quality, budget, args.timeout)
            slow = size == 4096 and name not in args.before_4096.split(",")
            if args.before and size in before_sizes and (budget is None or args.before_budget) and not slow:
                row["before"] = run_job(Path(args.before), path, size, args.quality, budget, args.timeout)
            print(json.dumps(row), flush=True)
            rows.append(row)
    auto = [r for r in rows if r["budget"] == "auto"]
    small = [r["now"].get("bake_s") for r in auto if r["mesh"] == "box" and r["texture_size"] == 4096]
    verdict = "n/a" if not small or None in small else ("pass" if max(small) <= TARGET_4096_S else "FAIL")
    print(
        json.dumps(
            {
                "benchmark": "bake",
                "machine": machine(),
                "quality": args.quality,
                "target": f"a 4096² bake of the box <= {TARGET_4096_S:.0f} s, within the default budget",
                "verdict": verdict,
                "within_the_default_budget": all(r["now"].get("within_budget") for r in auto),
                "within_the_smaller_budget": [
                    (r["mesh"], r["now"].get("within_budget")) for r in rows if r["budget"] != "auto"
                ],
                "rows": rows,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
