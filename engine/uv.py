"""Stage 2, uv: keep the mesh's UVs, unwrap with xatlas, or decide (``auto``); report UV quality.

xatlas crashes on some inputs (upstream jpcy/xatlas#151), so it runs in a child process with a time
limit, is retried once on a slightly jittered copy, and otherwise fails with :class:`UVError`.
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from engine.errors import UVError
from engine.mesh import Mesh
from engine.params import UV_MODES
from engine.raster import GLContext, rasterize_uv

MAX_AUTO_OVERLAP = 0.05


@dataclass(frozen=True)
class UVReport:
    """How the UVs were obtained and how good they are.

    mode: "keep" or "unwrap" (what was done). utilization: share of the texture's texels covered by a
    chart. overlap: share of covered texels that more than one triangle covers. seconds: wall time.
    attempts: xatlas runs (0 when kept). reason: why ``auto`` chose what it chose.
    """

    mode: str
    utilization: float
    overlap: float
    seconds: float
    attempts: int = 0
    reason: str = ""


def uv_quality(glctx: GLContext, uv: np.ndarray, faces: np.ndarray, size: int = 512) -> tuple[float, float]:
    """(utilization, overlap) of a UV layout rasterized at ``size``, wrapping UVs outside [0, 1]."""
    cov = rasterize_uv(glctx, uv, faces, size)
    covered = int(cov.mask.sum())
    if covered == 0:
        return 0.0, 0.0
    return covered / float(size * size), int((cov.count > 1.5).sum()) / float(covered)


def run_xatlas(
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    resolution: int = 1024,
    timeout_s: float = 120.0,
    jitter_seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Unwrap in a child process: (vmapping (V',), faces (F, 3), uvs (V', 2), attempts).

    A crash or a timeout is retried once with a 1e-4 relative vertex jitter; a second failure raises
    :class:`UVError` (code ``uv_unwrap_failed``). The caller's process is never at risk.
    """
    v = np.asarray(vertices, np.float64)
    diag = float(np.linalg.norm(v.max(0) - v.min(0))) or 1.0
    failures: list[str] = []
    for attempt in range(2):
        pts = v if attempt == 0 else v + np.random.default_rng(jitter_seed).normal(size=v.shape) * 1e-4 * diag
        with tempfile.TemporaryDirectory(prefix="meshtex-xatlas-") as tmp:
            src, dst = Path(tmp) / "in.npz", Path(tmp) / "out.npz"
            np.savez(
                src,
                vertices=pts.astype(np.float32),
                faces=np.asarray(faces, np.uint32),
                resolution=resolution,
            )
            try:
                proc = subprocess.run(
                    [sys.executable, "-m", "engine._xatlas_child", str(src), str(dst)],
                    capture_output=True,
                    timeout=timeout_s,
                    cwd=str(Path(__file__).resolve().parent.parent),
                )
            except subprocess.TimeoutExpired:
                failures.append(f"attempt {attempt + 1}: timed out after {timeout_s:.0f} s")
                continue
            if proc.returncode != 0 or not dst.exists():
                tail = proc.stderr.decode(errors="replace").strip().splitlines()[-1:] or [""]
                failures.append(f"attempt {attempt + 1}: exit code {proc.returncode} {tail[0]}".strip())
                continue
            out = np.load(dst)
            vmapping, indices, uvs = out["vmapping"], out["indices"], out["uvs"]
        if len(indices) != len(faces):
            failures.append(f"attempt {attempt + 1}: xatlas returned {len(indices)} faces for {len(faces)}")
            continue
        return vmapping.astype(np.int64), indices.astype(np.int64), uvs.astype(np.float64), attempt + 1
    raise UVError("xatlas could not unwrap the mesh (" + "; ".join(failures) + ")", code="uv_unwrap_failed")


def prepare_uv(
    mesh: Mesh,
    mode: str,
    glctx: GLContext,
    *,
    texture_size: int = 1024,
    timeout_s: float = 120.0,
) -> tuple[Mesh, UVReport]:
    """Return the mesh with the UVs to texture into and a :class:`UVReport`.

    ``keep`` needs complete UVs (code ``no_uv``); ``auto`` keeps complete, non-degenerate UVs whose
    overlap is under 5 % and unwraps otherwise; ``unwrap`` always runs xatlas.
    """
    if mode not in UV_MODES:
        raise ValueError(f"uv mode must be one of {UV_MODES}, got {mode!r}")
    start = time.perf_counter()
    reason = ""
    if mode in ("auto", "keep"):
        if not mesh.has_complete_uv:
            if mode == "keep":
                raise UVError("uv=keep was asked for but the mesh has no UVs on every face", code="no_uv")
            reason = "the mesh has no complete UVs"
        else:
            util, overlap = uv_quality(glctx, mesh.uv, mesh.faces)
            if mode == "keep":
                if util == 0.0:
                    raise UVError("uv=keep was asked for but the UVs cover no area", code="degenerate_uv")
                return mesh, UVReport("keep", util, overlap, time.perf_counter() - start)
            if util == 0.0:
                reason = "the UVs cover no area"
            elif overlap > MAX_AUTO_OVERLAP:
                reason = f"the UVs overlap ({overlap:.1%} of covered texels)"
            else:
                return mesh, UVReport("keep", util, overlap, time.perf_counter() - start, reason="usable UVs")
    vmapping, faces, uvs, attempts = run_xatlas(
        mesh.normalized_vertices(), mesh.faces, resolution=texture_size, timeout_s=timeout_s
    )
    unwrapped = mesh.with_uv(uvs, vmapping, faces)
    util, overlap = uv_quality(glctx, unwrapped.uv, unwrapped.faces)
    return unwrapped, UVReport(
        "unwrap", util, overlap, time.perf_counter() - start, attempts=attempts, reason=reason or "asked for"
    )
