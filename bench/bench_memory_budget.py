"""Peak memory of whole ``meshtex texture`` processes under the memory budget: ``tiny`` at 512², 4 and 16
views, default settings (the budget "auto" of the CPU unless ``--budget`` is given), one process per run.

Two peaks per run: the RSS of the process sampled by this script every 5 ms (``/proc/PID/status``,
the whole process from start to exit, model build and export included), and the job's own record
(``manifest.json`` ``memory.peak_bytes``: the budget's high-water mark, kept across its probe's resets).
Target: the 16-view peak within 1.3x of the 4-view peak under the defaults.

Usage:  .venv/bin/python bench/bench_memory_budget.py [--views 4,16] [--budget auto] [--quick]
``--quick`` runs 2 diffusion and 2 inversion steps (the same memory per step, far less time).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from _common import ROOT, machine


def sample_rss(pid: int, stop: threading.Event, out: dict) -> None:
    peak = 0
    while not stop.is_set():
        try:
            with open(f"/proc/{pid}/status") as fh:
                for line in fh:
                    if line.startswith("VmRSS:"):
                        peak = max(peak, int(line.split()[1]) * 1024)
        except (OSError, ValueError):
            pass
        stop.wait(0.005)
    out["peak"] = peak


def run(mesh: Path, views: int, budget: str, quick: bool, extra: list[str]) -> dict:
    with tempfile.TemporaryDirectory(prefix="meshtex-mem-") as tmp:
        cmd = [
            sys.executable,
            "-m",
            "cli.main",
            "texture",
            str(mesh),
            "--out",
            tmp,
            "--model",
            "tiny",
            "--device",
            "cpu",
            "--prompt",
            "a glazed ceramic donut",
            "--resolution",
            "512",
            "--views",
            str(views),
            "--memory-budget",
            budget,
            *(["--steps", "2", "--invert-steps", "2"] if quick else []),
            *extra,
        ]
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        stop, sampled = threading.Event(), {}
        sampler = threading.Thread(target=sample_rss, args=(proc.pid, stop, sampled))
        sampler.start()
        out, err = proc.communicate()
        stop.set()
        sampler.join()
        wall = time.perf_counter() - t0
        if proc.returncode:
            raise SystemExit(f"meshtex texture failed ({proc.returncode}):\n{err.decode()[-3000:]}")
        manifest = json.loads((Path(tmp) / "manifest.json").read_text())
    memory = manifest["memory"]
    return {
        "views": views,
        "budget": budget,
        "budget_gib": memory["budget_gib"],
        "sampled_peak_rss_gib": round(sampled["peak"] / 2**30, 3),
        "job_peak_gib": memory["peak_gib"],
        "within_budget": memory["within_budget"],
        "chunks": {k: v.get("chunk") for k, v in memory["stages"].items()},
        "per_view_mib": {
            k: round(v.get("per_view_bytes", 0) / 2**20, 1) for k, v in memory["stages"].items()
        },
        "checkpointing": memory["stages"].get("invert", {}).get("checkpointing"),
        "inversion_steps_run": manifest.get("params", {}).get("invert_steps"),
        "wall_s": round(wall, 1),
        "summary": json.loads(out.decode().strip().splitlines()[-1]),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--views", default="4,16")
    ap.add_argument("--budget", default="auto", help="--memory-budget of each run (default: auto)")
    ap.add_argument("--quick", action="store_true", help="2 diffusion and 2 inversion steps")
    ap.add_argument(
        "--mesh", default=None, help="default: the generated torus (model.glb of `meshtex sample`)"
    )
    ap.add_argument("--out", default=None)
    args, extra = ap.parse_known_args()
    with tempfile.TemporaryDirectory(prefix="meshtex-mem-mesh-") as tmp:
        mesh = Path(args.mesh) if args.mesh else Path(tmp) / "torus.glb"
        if not args.mesh:
            from cli.main import main as meshtex

            meshtex(["sample", str(mesh)])
        runs = [run(mesh, int(v), args.budget, args.quick, extra) for v in args.views.split(",")]
    base = runs[0]
    print(f"{'views':>5} {'budget':>8} {'sampled peak':>13} {'job peak':>9} {'ratio':>6}  chunks")
    for r in runs:
        r["ratio_to_first"] = round(r["sampled_peak_rss_gib"] / base["sampled_peak_rss_gib"], 3)
        print(
            f"{r['views']:>5} {r['budget_gib']:>6.2f}Gi {r['sampled_peak_rss_gib']:>11.3f}Gi "
            f"{r['job_peak_gib']:>7.3f}Gi {r['ratio_to_first']:>6.2f}  {r['chunks']}"
        )
    last = runs[-1]
    target = 1.3
    report = {
        "benchmark": "bench_memory_budget",
        "machine": machine(),
        "quick": args.quick,
        "runs": runs,
        "target_ratio": target,
        "verdict": "pass" if last["ratio_to_first"] <= target else "FAIL",
    }
    text = json.dumps(report, indent=2)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")


if __name__ == "__main__":
    main()
