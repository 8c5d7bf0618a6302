"""Shared helpers for the benchmark scripts in ``bench/`` (timing, test meshes, machine description)."""

from __future__ import annotations

import json
import os
import platform
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:  # let `python bench/NAME.py` import the engine without an install
    sys.path.insert(0, str(ROOT))

from service.testing.harness import free_port, wait_until  # noqa: E402, F401 - the benchmarks' harness


def time_calls(fn: Callable[[], Any], repeat: int) -> dict[str, Any]:
    """Call ``fn`` ``repeat`` times; wall-clock seconds as median, min and the raw list."""
    if repeat < 1:
        raise ValueError(f"repeat must be >= 1, got {repeat}")
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return {
        "repeat": repeat,
        "median_s": round(statistics.median(times), 4),
        "min_s": round(min(times), 4),
        "times_s": [round(t, 4) for t in times],
    }


def verdict(median_s: float, target_s: float | None) -> str:
    """``pass``/``FAIL`` against a target on the median, ``n/a`` without one."""
    if target_s is None:
        return "n/a"
    return "pass" if median_s <= target_s else "FAIL"


def normalized(vertices: np.ndarray) -> np.ndarray:
    """Centre on the bounding box and scale to a unit bounding sphere (as ``Mesh.normalized_vertices``)."""
    v = np.asarray(vertices, np.float64)
    center = 0.5 * (v.min(0) + v.max(0))
    radius = float(np.linalg.norm(v - center, axis=1).max()) or 1.0
    return ((v - center) / radius).astype(np.float32)


def icosphere(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (V, 3) float32 normalized, faces (F, 3) int64) of a trimesh icosphere."""
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    return normalized(m.vertices), np.asarray(m.faces, np.int64)


def spherical_uv(vertices: np.ndarray) -> np.ndarray:
    """(V, 2) float32 spherical UVs: u = atan2(x, z) / 2pi + 0.5, v = asin(y) / pi + 0.5."""
    v = np.asarray(vertices, np.float64)
    d = v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12)
    u = np.arctan2(d[:, 0], d[:, 2]) / (2.0 * np.pi) + 0.5
    w = np.arcsin(np.clip(d[:, 1], -1.0, 1.0)) / np.pi + 0.5
    return np.stack([u, w], axis=1).astype(np.float32)


def machine() -> dict[str, Any]:
    """nproc, CPU model, Python/torch versions and thread count."""
    info: dict[str, Any] = {"nproc": os.cpu_count(), "python": platform.python_version()}
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
        for line in out.splitlines():
            if line.startswith("Model name:"):
                info["cpu"] = line.split(":", 1)[1].strip()
    except (OSError, subprocess.SubprocessError):
        pass
    try:
        import torch

        info["torch"] = torch.__version__
        info["torch_threads"] = torch.get_num_threads()
    except ImportError:  # pragma: no cover - a dependency of the package
        pass
    return info


def report(name: str, rows: list[dict[str, Any]], extra: dict[str, Any] | None = None) -> None:
    """Print a fixed-width table, then the whole result as one JSON document."""
    print(f"# {name}")
    print(f"{'case':<44} {'median_s':>9} {'min_s':>9} {'target_s':>9}  verdict")
    for r in rows:
        target = "-" if r.get("target_s") is None else f"{r['target_s']:.2f}"
        print(f"{r['case']:<44} {r['median_s']:>9.4f} {r['min_s']:>9.4f} {target:>9}  {r['verdict']}")
    print(json.dumps({"benchmark": name, "machine": machine(), **(extra or {}), "results": rows}, indent=2))


@contextmanager
def redis_server() -> Iterator[int]:
    """A throwaway ``redis-server`` (no persistence) on a free port, answering; yields the port."""
    from service.testing.harness import redis_binary
    from service.testing.harness import redis_server as started

    if redis_binary() is None:
        sys.exit("redis-server is not installed")
    with started() as server:
        yield server.port
