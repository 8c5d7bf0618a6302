"""The xatlas estimator's calls (``engine.geometry.uv_estimate``): predicted seconds, the noise statistic, the
call (go / skip against the default 60 s budget) and xatlas's actual wall time as
``engine.geometry.uv.unwrap``
runs it (meshes over 20k faces: their parts, big parts cut along the projection's charts, as xatlas
meshes of their own), with true and false calls counted; ``--serial`` also times the whole mesh as one
xatlas mesh. xatlas runs in its child process with ``--cap`` seconds (default 90); a run past the
budget counts as "would not finish".

Meshes: jittered rough tori 10k-280k (scanner noise), a smooth torus, icospheres 5 and 6 and, when
../shared/meshes is there, the ogre, the bunny (a real scan), Spot subdivided (midpoint and loop, x2)
and the bunny subdivided once with scanner jitter (278k faces, the noisy scan).

    .venv/bin/python bench/bench_xatlas_estimate.py [--cap 90] [--only NAME ...] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from _common import ROOT, icosphere, machine, normalized

SHARED = ROOT.parent / "shared" / "meshes"
BUDGET_S = 60.0


def jitter(v: np.ndarray, f: np.ndarray, share: float, seed: int) -> np.ndarray:
    """Move each vertex along its normal by ``share`` of the mean edge length (Gaussian): a scanner's
    depth noise."""
    v = np.asarray(v, np.float64)
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    vn = np.zeros_like(v)
    for k in range(3):
        np.add.at(vn, f[:, k], n)
    vn /= np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-30)
    edge = float(np.linalg.norm(v[f[:, 1]] - v[f[:, 0]], axis=1).mean())
    noise = np.random.default_rng(seed).normal(size=len(v)) * share * edge
    return (v + vn * noise[:, None]).astype(np.float32)


def cases(names: set[str] | None) -> Iterator[tuple[str, np.ndarray, np.ndarray]]:
    import trimesh

    from engine.io.mesh import load_mesh
    from engine.io.samples import rough_torus, torus

    out: list[tuple[str, object]] = []
    for n in (10_000, 20_000, 40_000, 80_000, 160_000, 280_000, 500_000):
        out.append((f"rough_torus({n // 1000}k)", lambda n=n: _mesh(rough_torus(n))))
    out.append(("smooth torus 40k", lambda: _mesh(torus(segments=283, rings=71))))
    for level in (5, 6):
        out.append((f"icosphere({level})", lambda level=level: _ico(level)))

    def shared(name: str, path: str, sub: str = "", times: int = 0, noise: float = 0.0):
        def make():
            m = load_mesh(SHARED / path)
            v, f = m.normalized_vertices(), m.faces
            for _ in range(times):
                if sub == "loop":
                    v, f = trimesh.remesh.subdivide_loop(v, f)
                else:
                    v, f = trimesh.remesh.subdivide(v, f)
            if noise:
                v = jitter(np.asarray(v), np.asarray(f), noise, 0)
            return normalized(v), np.asarray(f, np.int64)

        if (SHARED / path).exists():
            out.append((name, make))

    shared("ogre", "ogre/ogre.obj")
    shared("bunny (scan)", "bunny/stanford-bunny.obj")
    shared("spot", "spot/spot_triangulated.obj")
    shared("spot midpoint x2", "spot/spot_triangulated.obj", "mid", 2)
    shared("spot loop x2", "spot/spot_triangulated.obj", "loop", 2)
    shared("face", "face/face.obj")
    shared("bunny x1 + scanner noise", "bunny/stanford-bunny.obj", "mid", 1, 0.3)
    for name, make in out:
        if names and not any(s in name for s in names):
            continue
        v, f = make()
        yield name, v, f


def _mesh(m) -> tuple[np.ndarray, np.ndarray]:
    return m.normalized_vertices(), m.faces


def _ico(level: int) -> tuple[np.ndarray, np.ndarray]:
    v, f = icosphere(level)
    return (v + np.random.default_rng(0).normal(size=v.shape) * 1e-4).astype(np.float32), f


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cap", type=float, default=90.0, help="xatlas's child timeout, seconds")
    ap.add_argument("--only", nargs="*", help="cases whose name contains one of these")
    ap.add_argument("--no-run", action="store_true", help="estimate only; do not run xatlas")
    ap.add_argument("--serial", action="store_true", help="also time xatlas on the whole mesh at once")
    ap.add_argument(
        "--unwrap", action="store_true", help="also time engine.geometry.uv.unwrap (default budget)"
    )
    ap.add_argument("--json", type=Path, help="write the rows here")
    args = ap.parse_args()

    from engine.errors import UVError
    from engine.geometry.uv import PROJECT_FIRST_FACES, split_parts, xatlas_atlas
    from engine.geometry.uv_estimate import estimate_xatlas
    from engine.geometry.uv_project import project_unwrap

    def timed(v, f, parts) -> float:
        t0 = time.perf_counter()
        try:
            xatlas_atlas(v, f, 1024, args.cap, 0, parts=parts)
            return time.perf_counter() - t0
        except UVError:
            return float("inf")

    def shown(t: float | None):
        return None if t is None else (round(t, 1) if t != float("inf") else f">{args.cap:g}")

    rows = []
    for name, v, f in cases(set(args.only) if args.only else None):
        t0 = time.perf_counter()
        # what engine.geometry.uv.unwrap does: big meshes get the projection first, and xatlas their parts
        parts = None
        if len(f) > PROJECT_FIRST_FACES:
            parts = split_parts(f, project_unwrap(v, f, resolution=1024).chart)
            parts = parts if len(parts) > 1 else None
        est = estimate_xatlas(v, f, parts=None if parts is None else [len(p) for p in parts])
        est_s = time.perf_counter() - t0
        left = BUDGET_S - 1.0
        call = "go" if est.fits(left) else "skip"
        actual = serial = None
        if not args.no_run:
            actual = timed(v, f, parts)
            if args.serial and parts is not None:
                serial = timed(v, f, None)
        right = None if actual is None else ((actual <= left) == (call == "go"))
        made = None
        if args.unwrap:
            from engine.geometry.uv import unwrap

            t0 = time.perf_counter()
            atlas = unwrap(v, f, resolution=1024)
            made = {"unwrap_s": round(time.perf_counter() - t0, 2), "method": atlas.method}
        row = {
            "mesh": name,
            "faces": len(f),
            "parts": est.parts,
            "largest": est.largest,
            "noise": round(est.noise, 3),
            "estimate_s": round(est_s, 3),
            "predicted_s": round(est.predicted_s, 1),
            "call": call,
            "xatlas_s": shown(actual),
            "one_mesh_s": shown(serial),
            "right": right,
            **(made or {}),
        }
        rows.append(row)
        print(json.dumps(row), flush=True)
    judged = [r for r in rows if r["right"] is not None]
    summary = {
        "machine": machine(),
        "budget_s": BUDGET_S,
        "true_calls": sum(r["right"] for r in judged),
        "false_go": sum(1 for r in judged if not r["right"] and r["call"] == "go"),
        "false_skip": sum(1 for r in judged if not r["right"] and r["call"] == "skip"),
    }
    print(json.dumps(summary))
    if args.json:
        args.json.write_text(json.dumps({"rows": rows, **summary}, indent=1))


if __name__ == "__main__":
    main()
