"""Stage 2, uv: keep the mesh's UVs, unwrap, or decide (``auto``); report UV quality.

An unwrap has a time budget (:data:`UNWRAP_BUDGET_S`). xatlas makes the better atlas, but its time
explodes on big noisy surfaces and it crashes on some inputs (upstream jpcy/xatlas#151), so it runs in a
child process within the budget (retried once on a slightly jittered copy if time is left). When it
does not finish, the projection atlas of :mod:`engine.uv_project` is used; on big meshes that one is
computed first, so the budget holds whatever xatlas does.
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
from engine.uv_project import project_unwrap

MAX_AUTO_OVERLAP = 0.05
UNWRAP_BUDGET_S = 60.0
# above this many faces the projection atlas is made before xatlas starts (a few seconds at 500k)
PROJECT_FIRST_FACES = 20_000
# xatlas's fastest rate seen on this 2-core CPU (0.15 ms a face on 44 smooth parts; 0.3-0.4 on one
# noisy surface): a mesh whose faces would take longer than the time left even at this rate is not
# tried (the budget stays a time budget; this only skips attempts that cannot finish)
XATLAS_MIN_S_PER_FACE = 1.5e-4


@dataclass(frozen=True)
class UVReport:
    """How the UVs were obtained and how good they are.

    mode: "keep" or "unwrap" (what was done). utilization: share of the texture's texels covered by a
    chart. overlap: share of covered texels that more than one triangle covers. seconds: wall time.
    attempts: xatlas runs (0 when kept). reason: why ``auto`` chose what it chose. method: "xatlas" or
    "projection" for an unwrap, "" when kept. charts: charts of the unwrap (0 when kept). fallback: why
    xatlas was not used, when it was not.
    """

    mode: str
    utilization: float
    overlap: float
    seconds: float
    attempts: int = 0
    reason: str = ""
    method: str = ""
    charts: int = 0
    fallback: str = ""


@dataclass(frozen=True)
class Unwrapped:
    """A fresh atlas: vmapping (V',) input vertex of each output vertex, faces (F, 3) into the output
    vertices (the input's face order), uvs (V', 2) in [0, 1], method "xatlas" or "projection", attempts
    (xatlas runs), charts, fallback (why xatlas was not used, else ""), chart (F,) chart of each face
    (projection atlases; None from xatlas)."""

    vmapping: np.ndarray
    faces: np.ndarray
    uvs: np.ndarray
    method: str
    attempts: int
    charts: int
    fallback: str = ""
    chart: np.ndarray | None = None


def uv_quality(glctx: GLContext, uv: np.ndarray, faces: np.ndarray, size: int = 512) -> tuple[float, float]:
    """(utilization, overlap) of a UV layout rasterized at ``size``, wrapping UVs outside [0, 1]."""
    cov = rasterize_uv(glctx, uv, faces, size)
    covered = int(cov.mask.sum())
    if covered == 0:
        return 0.0, 0.0
    return covered / float(size * size), int((cov.count > 1.5).sum()) / float(covered)


def _xatlas(
    vertices: np.ndarray, faces: np.ndarray, resolution: int, timeout_s: float, jitter_seed: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, int]:
    """xatlas in child processes: (vmapping, faces, uvs, attempts, charts) or :class:`UVError`. The two
    attempts share ``timeout_s``; the second runs only with time left."""
    v = np.asarray(vertices, np.float64)
    diag = float(np.linalg.norm(v.max(0) - v.min(0))) or 1.0
    failures: list[str] = []
    deadline = time.perf_counter() + timeout_s
    for attempt in range(2):
        left = deadline - time.perf_counter()
        if attempt and left < 0.05 * timeout_s:
            failures.append(f"attempt {attempt + 1}: no time left in the {timeout_s:.0f} s budget")
            break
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
                    timeout=max(left, 1e-3),
                    cwd=str(Path(__file__).resolve().parent.parent),
                )
            except subprocess.TimeoutExpired:
                failures.append(f"attempt {attempt + 1}: timed out after {max(left, 0):.0f} s")
                continue
            if proc.returncode != 0 or not dst.exists():
                tail = proc.stderr.decode(errors="replace").strip().splitlines()[-1:] or [""]
                failures.append(f"attempt {attempt + 1}: exit code {proc.returncode} {tail[0]}".strip())
                continue
            out = np.load(dst)
            vmapping, indices, uvs, charts = out["vmapping"], out["indices"], out["uvs"], int(out["charts"])
        if len(indices) != len(faces):
            failures.append(f"attempt {attempt + 1}: xatlas returned {len(indices)} faces for {len(faces)}")
            continue
        return (
            vmapping.astype(np.int64),
            indices.astype(np.int64),
            uvs.astype(np.float64),
            attempt + 1,
            charts,
        )
    raise UVError("xatlas could not unwrap the mesh (" + "; ".join(failures) + ")", code="uv_unwrap_failed")


def run_xatlas(
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    resolution: int = 1024,
    timeout_s: float = 120.0,
    jitter_seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Unwrap in a child process: (vmapping (V',), faces (F, 3), uvs (V', 2), attempts).

    A crash or a timeout is retried once with a 1e-4 relative vertex jitter, within the same
    ``timeout_s``; a second failure raises :class:`UVError` (code ``uv_unwrap_failed``). The caller's
    process is never at risk.
    """
    vmapping, faces_out, uvs, attempts, _charts = _xatlas(vertices, faces, resolution, timeout_s, jitter_seed)
    return vmapping, faces_out, uvs, attempts


def unwrap(
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    resolution: int = 1024,
    budget_s: float = UNWRAP_BUDGET_S,
    jitter_seed: int = 0,
) -> Unwrapped:
    """A fresh atlas within ``budget_s``: xatlas's when it finishes in time, else the projection atlas
    (made first on meshes over :data:`PROJECT_FIRST_FACES` faces, so that xatlas gets what is left)."""
    if budget_s <= 0:
        raise ValueError(f"budget_s must be > 0, got {budget_s}")
    start = time.perf_counter()
    projected = None
    if len(faces) > PROJECT_FIRST_FACES:
        projected = project_unwrap(vertices, faces, resolution=resolution)
    # without a projection ready, keep a share of the budget for making it after a failure
    # what is left, less a margin for measuring the atlas after (and for the projection if not made)
    left = (budget_s - (time.perf_counter() - start)) * (1.0 if projected is not None else 0.9) - 1.0
    hopeless = len(faces) * XATLAS_MIN_S_PER_FACE
    if hopeless > left:
        why = (
            f"xatlas would need at least {hopeless:.0f} s for {len(faces)} faces, more than the "
            f"{max(left, 0):.0f} s left of the {budget_s:g} s budget"
        )
    else:
        try:
            vm, f, uv, attempts, charts = _xatlas(vertices, faces, resolution, left, jitter_seed)
            return Unwrapped(vm, f, uv, "xatlas", attempts, charts)
        except UVError as exc:
            why = exc.message
    if projected is None:
        projected = project_unwrap(vertices, faces, resolution=resolution)
    return Unwrapped(
        projected.vmapping,
        projected.faces,
        projected.uvs,
        "projection",
        2,
        projected.charts,
        fallback=why,
        chart=projected.chart,
    )


def prepare_uv(
    mesh: Mesh,
    mode: str,
    glctx: GLContext,
    *,
    texture_size: int = 1024,
    budget_s: float = UNWRAP_BUDGET_S,
) -> tuple[Mesh, UVReport]:
    """Return the mesh with the UVs to texture into and a :class:`UVReport`.

    ``keep`` needs complete UVs (code ``no_uv``); ``auto`` keeps complete, non-degenerate UVs whose
    overlap is under 5 % and unwraps otherwise; ``unwrap`` always makes a fresh atlas (:func:`unwrap`).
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
    atlas = unwrap(mesh.normalized_vertices(), mesh.faces, resolution=texture_size, budget_s=budget_s)
    unwrapped = mesh.with_uv(atlas.uvs, atlas.vmapping, atlas.faces)
    util, overlap = uv_quality(glctx, unwrapped.uv, unwrapped.faces)
    return unwrapped, UVReport(
        "unwrap",
        util,
        overlap,
        time.perf_counter() - start,
        attempts=atlas.attempts,
        reason=reason or "asked for",
        method=atlas.method,
        charts=atlas.charts,
        fallback=atlas.fallback,
    )
