"""xatlas unwrap (``engine.geometry.uv.run_xatlas``, child process) of ~20k and ~80k faces; target <= 15
s for 80k.

Meshes: icosphere(5) (20,480 faces) and icosphere(6) (81,920 faces), normalized and given a deterministic
1e-4 jitter, because an exact icosphere(6) makes xatlas segfault on its first attempt (the engine then
retries on a jittered copy, which would time two runs). The ogre (124k faces) from
/work/shared/meshes/ogre/ogre.obj is timed too when present (``--no-ogre`` skips it). Each timing includes
the child process start and the .npz round trip, as the pipeline pays them.

Usage: .venv/bin/python bench/bench_xatlas.py [--repeat N (default 1)] [--no-ogre]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from _common import icosphere, report, time_calls, verdict

TARGET_80K_S = 15.0
OGRE = Path("/work/shared/meshes/ogre/ogre.obj")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=1, help="timed unwraps per mesh (default 1, they are slow)")
    ap.add_argument("--resolution", type=int, default=1024, help="xatlas pack resolution")
    ap.add_argument("--timeout", type=float, default=300.0, help="per-attempt child timeout, seconds")
    ap.add_argument("--no-ogre", action="store_true", help=f"skip {OGRE}")
    args = ap.parse_args()

    from engine.geometry.uv import run_xatlas

    cases: list[tuple[str, np.ndarray, np.ndarray, float | None]] = []
    for level, target in ((5, None), (6, TARGET_80K_S)):
        v, f = icosphere(level)
        v = (v + np.random.default_rng(0).normal(size=v.shape) * 1e-4).astype(np.float32)
        cases.append((f"icosphere({level}) jittered", v, f, target))
    if OGRE.exists() and not args.no_ogre:
        from engine.io.mesh import load_mesh

        mesh = load_mesh(OGRE)
        cases.append(("ogre.obj", mesh.normalized_vertices(), mesh.faces, None))

    rows = []
    for name, v, f, target in cases:
        attempts: list[int] = []
        uv_counts: list[int] = []

        def unwrap(v=v, f=f, attempts=attempts, uv_counts=uv_counts) -> None:
            vmapping, _faces, _uvs, n = run_xatlas(v, f, resolution=args.resolution, timeout_s=args.timeout)
            attempts.append(n)
            uv_counts.append(len(vmapping))

        stats = time_calls(unwrap, args.repeat)
        rows.append(
            {
                "case": f"xatlas {name} ({len(f)} faces)",
                **stats,
                "target_s": target,
                "verdict": verdict(stats["median_s"], target),
                "faces": len(f),
                "attempts": attempts,
                "uv_vertices": uv_counts[-1],
            }
        )
    report("xatlas", rows, {"resolution": args.resolution})


if __name__ == "__main__":
    main()
