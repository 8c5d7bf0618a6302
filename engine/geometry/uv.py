"""Stage 2, uv: keep the mesh's UVs, unwrap, or decide (``auto``); report UV quality.

An unwrap has a time budget (:data:`UNWRAP_BUDGET_S`). xatlas makes the better atlas, but its time
explodes on big noisy surfaces and it crashes on some inputs (upstream jpcy/xatlas#151), so it runs in a
child process within the budget (retried once on a slightly jittered copy if time is left). When it
does not finish, the projection atlas of :mod:`engine.geometry.uv_project` is used; on big meshes that one is
computed first, so the budget holds whatever xatlas does.
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from engine.errors import CanceledError, UVError
from engine.geometry.raster import GLContext, rasterize_uv
from engine.geometry.uv_estimate import XatlasEstimate, estimate_xatlas
from engine.geometry.uv_project import project_unwrap
from engine.meshdata import Mesh
from engine.params import UV_MODES
from engine.scratch import scratch_prefix

MAX_AUTO_OVERLAP = 0.05
UNWRAP_BUDGET_S = 60.0
# above this many faces the projection atlas is made before xatlas starts (a few seconds at 500k)
PROJECT_FIRST_FACES = 20_000
# how often a running xatlas child is checked for a cancel
POLL_S = 0.25
# a connected part over twice this many faces is cut along the projection atlas's charts for xatlas,
# so that its threads chart the pieces at once (xatlas charts one part on one thread)
CLUSTER_FACES = 12_000


@dataclass(frozen=True)
class UVReport:
    """How the UVs were obtained and how good they are.

    mode: "keep" or "unwrap" (what was done). utilization: share of the texture's texels covered by a
    chart. overlap: share of covered texels that more than one triangle covers. seconds: wall time.
    attempts: xatlas runs (0 when kept). reason: why ``auto`` chose what it chose. method: "xatlas" or
    "projection" for an unwrap, "" when kept. charts: charts of the unwrap (0 when kept). fallback: why
    xatlas was not used, when it was not. estimate: the xatlas estimate made before deciding
    (:class:`engine.geometry.uv_estimate.XatlasEstimate` as a dict), or None when none was needed.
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
    estimate: dict | None = None


@dataclass(frozen=True)
class Unwrapped:
    """A fresh atlas: vmapping (V',) input vertex of each output vertex, faces (F, 3) into the output
    vertices (the input's face order), uvs (V', 2) in [0, 1], method "xatlas" or "projection", attempts
    (xatlas runs), charts, fallback (why xatlas was not used, else ""), chart (F,) chart of each face
    (projection atlases; None from xatlas), estimate (the xatlas estimate, when one was made)."""

    vmapping: np.ndarray
    faces: np.ndarray
    uvs: np.ndarray
    method: str
    attempts: int
    charts: int
    fallback: str = ""
    chart: np.ndarray | None = None
    estimate: XatlasEstimate | None = None


def uv_quality(glctx: GLContext, uv: np.ndarray, faces: np.ndarray, size: int = 512) -> tuple[float, float]:
    """(utilization, overlap) of a UV layout rasterized at ``size``, wrapping UVs outside [0, 1]."""
    cov = rasterize_uv(glctx, uv, faces, size)
    covered = int(cov.mask.sum())
    if covered == 0:
        return 0.0, 0.0
    return covered / float(size * size), int((cov.count > 1.5).sum()) / float(covered)


def _run_child(
    args: list[str], timeout_s: float, should_cancel: Callable[[], bool] | None
) -> tuple[int, bytes]:
    """Run a child to its end: (exit code, stderr); :class:`subprocess.TimeoutExpired` past
    ``timeout_s``, :class:`CanceledError` when ``should_cancel`` turns true. The child is killed on
    every way out but its own end (an exception from ``should_cancel`` included)."""
    deadline = time.perf_counter() + timeout_s
    with tempfile.TemporaryFile() as err:
        proc = subprocess.Popen(
            args, stdout=subprocess.DEVNULL, stderr=err, cwd=str(Path(__file__).resolve().parent.parent)
        )
        try:
            while True:
                try:
                    code = proc.wait(timeout=max(1e-3, min(POLL_S, deadline - time.perf_counter())))
                    break
                except subprocess.TimeoutExpired:
                    if time.perf_counter() >= deadline:
                        raise subprocess.TimeoutExpired(args, timeout_s) from None
                    if should_cancel is not None and should_cancel():
                        raise CanceledError("the job was canceled") from None
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        err.seek(0)
        return code, err.read()


def _part_arrays(faces: np.ndarray, parts: list[np.ndarray]) -> tuple[list[np.ndarray], dict]:
    """Each part's own vertices (``used``, indices into the mesh's) and the child's part arrays."""
    used, local = [], []
    for fi in parts:
        u, inv = np.unique(faces[fi], return_inverse=True)
        used.append(u)
        local.append(inv.reshape(-1, 3))
    arrays = {
        "faces": np.concatenate(local).astype(np.uint32),
        "part_faces": np.concatenate([[0], np.cumsum([len(fi) for fi in parts])]),
        "part_vertices": np.concatenate([[0], np.cumsum([len(u) for u in used])]),
    }
    return used, arrays


def xatlas_atlas(
    vertices: np.ndarray,
    faces: np.ndarray,
    resolution: int,
    timeout_s: float,
    jitter_seed: int,
    should_cancel: Callable[[], bool] | None = None,
    parts: list[np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, int]:
    """xatlas in child processes: (vmapping, faces, uvs, attempts, charts) or :class:`UVError`. The two
    attempts share ``timeout_s``; the second runs only with time left. ``parts`` (face indices of each
    independent part, covering every face once): each goes to xatlas as its own mesh, so that its
    threads chart them at once; the parts are packed into one atlas and the result is in the input's
    face order as without them."""
    v = np.asarray(vertices, np.float64)
    faces = np.asarray(faces, np.int64)
    used: list[np.ndarray] = []
    arrays = {"faces": np.asarray(faces, np.uint32)}
    if parts is not None:
        used, arrays = _part_arrays(faces, parts)
    diag = float(np.linalg.norm(v.max(0) - v.min(0))) or 1.0
    failures: list[str] = []
    deadline = time.perf_counter() + timeout_s
    for attempt in range(2):
        left = deadline - time.perf_counter()
        if attempt and left < 0.05 * timeout_s:
            failures.append(f"attempt {attempt + 1}: no time left in the {timeout_s:.0f} s budget")
            break
        pts = v if attempt == 0 else v + np.random.default_rng(jitter_seed).normal(size=v.shape) * 1e-4 * diag
        with tempfile.TemporaryDirectory(prefix=scratch_prefix("xatlas")) as tmp:
            src, dst = Path(tmp) / "in.npz", Path(tmp) / "out.npz"
            np.savez(
                src,
                vertices=(pts if parts is None else pts[np.concatenate(used)]).astype(np.float32),
                resolution=resolution,
                **arrays,
            )
            try:
                code, stderr = _run_child(
                    [sys.executable, "-m", "engine.geometry.xatlas_child", str(src), str(dst)],
                    max(left, 1e-3),
                    should_cancel,
                )
            except subprocess.TimeoutExpired:
                failures.append(f"attempt {attempt + 1}: timed out after {max(left, 0):.0f} s")
                continue
            if code != 0 or not dst.exists():
                tail = stderr.decode(errors="replace").strip().splitlines()[-1:] or [""]
                failures.append(f"attempt {attempt + 1}: exit code {code} {tail[0]}".strip())
                continue
            out = np.load(dst)
            vmapping, indices, uvs, charts = out["vmapping"], out["indices"], out["uvs"], int(out["charts"])
            if parts is not None:
                counts = np.diff(out["out_faces"])
                if len(counts) != len(parts) or any(int(c) != len(p) for c, p in zip(counts, parts)):
                    failures.append(f"attempt {attempt + 1}: xatlas returned other face counts for the parts")
                    continue
                offsets = out["out_vertices"]
                vmapping, indices = _from_parts(parts, used, offsets, vmapping, indices, len(faces))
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


def _from_parts(
    parts: list[np.ndarray],
    used: list[np.ndarray],
    out_vertices: np.ndarray,
    vmapping: np.ndarray,
    indices: np.ndarray,
    n_faces: int,
) -> tuple[np.ndarray, np.ndarray]:
    """The parts' results (one after another) as one mesh's: vmapping into the input's vertices, faces
    in the input's order."""
    vm = np.empty(len(vmapping), np.int64)
    out = np.empty((n_faces, 3), np.int64)
    row = 0
    for k, fi in enumerate(parts):
        a, b = int(out_vertices[k]), int(out_vertices[k + 1])
        vm[a:b] = used[k][vmapping[a:b]]
        out[fi] = indices[row : row + len(fi)].astype(np.int64) + a
        row += len(fi)
    return vm, out


def split_parts(
    faces: np.ndarray, chart: np.ndarray | None, cluster_faces: int | None = None
) -> list[np.ndarray]:
    """Face indices of the mesh's independent parts: its connected components, each one over
    ``2 * cluster_faces`` faces cut further along ``chart`` (the projection atlas's charts, which follow
    the surface's main directions), so that xatlas can chart a big single part on several threads."""
    from engine.geometry.uv_project import connected_labels, face_adjacency

    cluster_faces = cluster_faces or CLUSTER_FACES
    labels = connected_labels(len(faces), face_adjacency(faces))
    order = np.argsort(labels, kind="stable")
    cuts = np.flatnonzero(np.diff(labels[order])) + 1
    parts = []
    for comp in np.split(order, cuts):
        if chart is None or len(comp) <= 2 * cluster_faces:
            parts.append(comp)
            continue
        sub = chart[comp]
        o = np.argsort(sub, kind="stable")
        parts.extend(comp[g] for g in np.split(o, np.flatnonzero(np.diff(sub[o])) + 1))
    return parts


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
    vmapping, faces_out, uvs, attempts, _charts = xatlas_atlas(
        vertices, faces, resolution, timeout_s, jitter_seed
    )
    return vmapping, faces_out, uvs, attempts


def unwrap(
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    resolution: int = 1024,
    budget_s: float = UNWRAP_BUDGET_S,
    jitter_seed: int = 0,
    should_cancel: Callable[[], bool] | None = None,
) -> Unwrapped:
    """A fresh atlas within ``budget_s``: xatlas's when it finishes in time, else the projection atlas
    (made first on meshes over :data:`PROJECT_FIRST_FACES` faces, so that xatlas gets what is left).
    xatlas is not started when :func:`engine.geometry.uv_estimate.estimate_xatlas` says it cannot finish
    in the
    time left: a noisy scan goes to the projection at once."""
    if budget_s <= 0:
        raise ValueError(f"budget_s must be > 0, got {budget_s}")
    start = time.perf_counter()
    projected = None
    if len(faces) > PROJECT_FIRST_FACES:
        projected = project_unwrap(vertices, faces, resolution=resolution)
    # without a projection ready, keep a share of the budget for making it after a failure
    # what is left, less a margin for measuring the atlas after (and for the projection if not made)
    # a big single part is cut along the projection's charts so that xatlas charts it on every core
    parts = split_parts(np.asarray(faces, np.int64), projected.chart) if projected is not None else None
    parts = parts if parts is not None and len(parts) > 1 else None
    est = estimate_xatlas(vertices, faces, parts=None if parts is None else [len(p) for p in parts])
    left = (budget_s - (time.perf_counter() - start)) * (1.0 if projected is not None else 0.9) - 1.0
    if not est.fits(left):
        why = (
            f"xatlas would need at least {est.predicted_s:.0f} s for {len(faces)} faces "
            f"({est.parts} parts, the largest {est.largest}; surface noise {est.noise:.2f}), more than the "
            f"{max(left, 0):.0f} s left of the {budget_s:g} s budget"
        )
    else:
        try:
            vm, f, uv, attempts, charts = xatlas_atlas(
                vertices, faces, resolution, left, jitter_seed, should_cancel, parts=parts
            )
            return Unwrapped(vm, f, uv, "xatlas", attempts, charts, estimate=est)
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
        estimate=est,
    )


def decide_uv(
    mesh: Mesh,
    mode: str,
    glctx: GLContext,
    *,
    texture_size: int = 1024,
    budget_s: float = UNWRAP_BUDGET_S,
    should_cancel: Callable[[], bool] | None = None,
) -> tuple[Unwrapped | None, UVReport]:
    """The atlas to texture into (None: keep the mesh's own UVs) and a :class:`UVReport`.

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
                return None, UVReport("keep", util, overlap, time.perf_counter() - start)
            if util == 0.0:
                reason = "the UVs cover no area"
            elif overlap > MAX_AUTO_OVERLAP:
                reason = f"the UVs overlap ({overlap:.1%} of covered texels)"
            else:
                return None, UVReport("keep", util, overlap, time.perf_counter() - start, reason="usable UVs")
    atlas = unwrap(
        mesh.normalized_vertices(),
        mesh.faces,
        resolution=texture_size,
        budget_s=budget_s,
        should_cancel=should_cancel,
    )
    util, overlap = uv_quality(glctx, atlas.uvs, atlas.faces)
    return atlas, UVReport(
        "unwrap",
        util,
        overlap,
        time.perf_counter() - start,
        attempts=atlas.attempts,
        reason=reason or "asked for",
        method=atlas.method,
        charts=atlas.charts,
        fallback=atlas.fallback,
        estimate=None if atlas.estimate is None else atlas.estimate.as_dict(),
    )


def prepare_uv(
    mesh: Mesh,
    mode: str,
    glctx: GLContext,
    *,
    texture_size: int = 1024,
    budget_s: float = UNWRAP_BUDGET_S,
    should_cancel: Callable[[], bool] | None = None,
) -> tuple[Mesh, UVReport]:
    """Return the mesh with the UVs to texture into and a :class:`UVReport` (see :func:`decide_uv`)."""
    atlas, report = decide_uv(
        mesh, mode, glctx, texture_size=texture_size, budget_s=budget_s, should_cancel=should_cancel
    )
    if atlas is None:
        return mesh, report
    return mesh.with_uv(atlas.uvs, atlas.vmapping, atlas.faces), report
