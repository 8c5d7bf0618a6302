"""Will xatlas finish in time? A cheap estimate made before it starts (O(F log F), under a second at 500k).

xatlas's time grows with the faces of each connected part (it charts one part per task) and, much more
steeply, with surface noise: on a scan every face bends a little against its neighbours, in random
directions, so xatlas's chart growing stalls on millions of tiny candidate merges. Curvature bends
coherently (a smooth surface is mostly convex, or mostly concave, over a neighbourhood); noise does not.
The statistic is the share of *concave* edges among the edges that bend at all: near 0.5 on a noisy
scan, 0.2-0.35 on modelled meshes (even detailed ones such as the ogre). The spread of dihedral angles
does not separate them: the ogre's is a rough torus's.

The model: a part of ``n`` faces takes ``rate(q) * n * (n / 1e4) ** growth(q)`` seconds on one thread;
xatlas charts its parts on all the cores at once, so ``t = T0 + max(the largest part's, the sum over
the threads)``. The constants are fitted on a 2-core host (``bench/bench_xatlas_estimate.py``);
between the smooth and the noisy class they are interpolated linearly in the statistic ``q``. A faster
host makes the estimate cautious, never hopeful.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass

import numpy as np

from engine.geometry.uv_project import connected_labels, face_adjacency

# fitted to bench/bench_xatlas_estimate.py's runs on a 2-core AMD EPYC VM (docs/benchmarks.md, section
# 20): seconds a face on one thread at 10k faces a part, and how that grows with the part's faces
T0_S = 0.6  # the child's start and the .npz round trip
SMOOTH_Q, NOISY_Q = 0.30, 0.44
SMOOTH_RATE, SMOOTH_GROWTH = 2.7e-4, 0.0
NOISY_RATE, NOISY_GROWTH = 7.0e-4, 0.25
# an edge "bends" when its faces' normals differ by more than this (flat regions carry no signal)
BEND_COS = float(np.cos(np.radians(1.0)))
# how much longer than predicted xatlas may take and still be started (the budget stays a hard limit)
SAFETY = 1.25


@dataclass(frozen=True)
class XatlasEstimate:
    """predicted_s: xatlas's predicted wall time. noise: share of concave edges among bent ones (0.5 is
    pure noise). parts: connected parts. largest: faces of the largest part. faces: all faces."""

    predicted_s: float
    noise: float
    parts: int
    largest: int
    faces: int

    def fits(self, left_s: float) -> bool:
        """Whether xatlas is worth starting with ``left_s`` seconds of budget."""
        return SAFETY * self.predicted_s <= left_s

    def as_dict(self) -> dict:
        return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in asdict(self).items()}


def concave_share(vertices: np.ndarray, faces: np.ndarray, pairs: np.ndarray | None = None) -> float:
    """Share of concave edges among the edges whose faces bend by more than 1 degree (0.5: noise)."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    pairs = face_adjacency(f) if pairs is None else pairs
    if not len(pairs):
        return 0.0
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
    a, b = pairs[:, 0], pairs[:, 1]
    bent = np.einsum("ij,ij->i", n[a], n[b]) < BEND_COS
    if not bent.any():
        return 0.0
    a, b = a[bent], b[bent]
    fa, fb = f[a], f[b]
    # the corner of b that is not on the shared edge
    outside = ~(fb[:, :, None] == fa[:, None, :]).any(2)
    far = fb[np.arange(len(fb)), outside.argmax(1)]
    above = np.einsum("ij,ij->i", n[a], v[far] - v[fa[:, 0]]) > 0
    return float(above.mean())


def cores() -> int:
    """The CPUs this process may run on (xatlas's threads use them all)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def estimate_xatlas(
    vertices: np.ndarray, faces: np.ndarray, *, parts: list[int] | None = None, threads: int | None = None
) -> XatlasEstimate:
    """Predict xatlas's wall time on this mesh from its parts and its noise (see the module doc).
    ``parts``: the face counts of the parts xatlas is given (default: the connected components);
    xatlas charts them on ``threads`` threads (default: :func:`cores`) at once, so the time is the
    larger of the biggest part's and the parts' total over the threads."""
    f = np.asarray(faces, np.int64)
    if not len(f):
        return XatlasEstimate(T0_S, 0.0, 0, 0, 0)
    pairs = face_adjacency(f)
    if parts is None:
        sizes = np.bincount(connected_labels(len(f), pairs))
        sizes = sizes[sizes > 0].astype(np.float64)
    else:
        sizes = np.asarray(parts, np.float64)
    q = concave_share(vertices, f, pairs)
    w = float(np.clip((q - SMOOTH_Q) / (NOISY_Q - SMOOTH_Q), 0.0, 1.0))
    rate = SMOOTH_RATE + w * (NOISY_RATE - SMOOTH_RATE)
    growth = SMOOTH_GROWTH + w * (NOISY_GROWTH - SMOOTH_GROWTH)
    each = rate * sizes * np.maximum(sizes / 1e4, 1.0) ** growth
    t = T0_S + max(float(each.max()), float(each.sum()) / (threads or cores()))
    return XatlasEstimate(t, q, len(sizes), int(sizes.max()), len(f))
