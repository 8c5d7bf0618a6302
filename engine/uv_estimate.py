"""Will xatlas finish in time? A cheap estimate made before it starts (O(F log F), under a second at 500k).

xatlas's time grows with the faces of each connected part (it charts one part per task) and, much more
steeply, with surface noise: on a scan every face bends a little against its neighbours, in random
directions, so xatlas's chart growing stalls on millions of tiny candidate merges. Curvature bends
coherently (a smooth surface is mostly convex, or mostly concave, over a neighbourhood); noise does not.
The statistic is the share of *concave* edges among the edges that bend at all: near 0.5 on a noisy
scan, 0.2-0.35 on modelled meshes (even detailed ones such as the ogre). The spread of dihedral angles
does not separate them: the ogre's is a rough torus's.

The model is ``t = T0 + sum over parts of rate(q) * n * (n / 1e4) ** growth(q)`` with wall-clock
constants fitted on a 2-core host (``bench/bench_xatlas.py --calibrate``); between the smooth and the
noisy class both are interpolated linearly in the statistic ``q``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from engine.uv_project import connected_labels, face_adjacency

# fitted by bench/bench_xatlas.py --calibrate (docs/benchmarks.md, section 20)
T0_S = 0.6
SMOOTH_Q, NOISY_Q = 0.36, 0.45
SMOOTH_RATE, SMOOTH_GROWTH = 1.6e-4, 0.0  # seconds a face at 10k faces a part; exponent above that
NOISY_RATE, NOISY_GROWTH = 2.4e-4, 0.3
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


def estimate_xatlas(vertices: np.ndarray, faces: np.ndarray) -> XatlasEstimate:
    """Predict xatlas's wall time on this mesh from its parts and its noise (see the module doc)."""
    f = np.asarray(faces, np.int64)
    if not len(f):
        return XatlasEstimate(T0_S, 0.0, 0, 0, 0)
    pairs = face_adjacency(f)
    labels = connected_labels(len(f), pairs)
    sizes = np.bincount(labels)
    sizes = sizes[sizes > 0].astype(np.float64)
    q = concave_share(vertices, f, pairs)
    w = float(np.clip((q - SMOOTH_Q) / (NOISY_Q - SMOOTH_Q), 0.0, 1.0))
    rate = SMOOTH_RATE + w * (NOISY_RATE - SMOOTH_RATE)
    growth = SMOOTH_GROWTH + w * (NOISY_GROWTH - SMOOTH_GROWTH)
    t = T0_S + float((rate * sizes * np.maximum(sizes / 1e4, 1.0) ** growth).sum())
    return XatlasEstimate(t, q, len(sizes), int(sizes.max()), len(f))
