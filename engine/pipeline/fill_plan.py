"""Fill views: what some exterior camera can see of a mesh, what the job's views saw of it, and the extra
cameras, chosen greedily, that see the rest, so the model paints it instead of a push-pull blur.

Visibility is measured on a G x G grid over the diffusion's UV atlas (G = min(texture size, view
resolution, :data:`MAX_GRID`)) with the bake's own rule: a texel is seen by a view when a bilinear tap
of one of its weighted pixels (``|cos|^power`` on the mesh, as the bake weighs them) lands on it. The
candidates are :func:`engine.geometry.cameras.fibonacci_directions` over the whole sphere plus the job's
views. Also the fill's inversion's share of the main one's steps, and the splat of views onto the grid.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
import torch
import torch.nn.functional as F

from engine.geometry.cameras import Camera, camera_from_direction, fibonacci_directions
from engine.geometry.project import splat, taps, view_weights
from engine.geometry.raster import GBuffers, GLContext, rasterize, rasterize_uv
from engine.meshdata import Mesh
from engine.params import TextureParams

MAX_GRID = 512  # side of the visibility grid: one cell per 2 x 2 texels of a 1024 texture
RASTER_CHUNK = 8  # candidate views rasterized at once (their G-buffers are dropped after each chunk)
MIN_GAIN = 2e-4  # a pick that adds fewer than this share of the visible texels is not worth a view
ZOOM_MARGIN = 0.15  # context around the unseen region in a zoomed fill view, as a share of its size
MAX_ZOOM = 3.0  # a fill view is at most 3x closer than a full view: the model still sees what it paints


@dataclass(frozen=True)
class Visibility:
    """What the candidate cameras see of the atlas.

    size: G. candidates: the K candidate cameras. weight: (K, G*G) float16, the bake weight each
    candidate gives each texel (0: unseen). visible: (G*G,) bool texels some candidate sees.
    """

    size: int
    candidates: list[Camera]
    weight: torch.Tensor
    visible: torch.Tensor

    @property
    def count(self) -> int:
        return int(self.visible.sum())


@dataclass(frozen=True)
class FillPlan:
    """The chosen fill views.

    cameras: the fill views in pick order, framed. added: texels each one adds to what was seen before
    it. seen_before: (G*G,) bool texels the job's views saw; seen_after: with the fill views.
    reason: why the picking stopped ("target", "cap", "no_gain", "off").
    """

    cameras: list[Camera]
    added: list[int]
    seen_before: torch.Tensor
    seen_after: torch.Tensor
    reason: str


def grid_size(texture_size: int, resolution: int) -> int:
    """The visibility grid's side: about one cell per view pixel (a finer grid would count the gaps
    between a view's pixels as unseen), at most the texture's side and :data:`MAX_GRID`."""
    return min(int(texture_size), int(resolution), MAX_GRID)


def texel_weights(
    gbuf: GBuffers,
    size: int,
    power: float,
    view_weight: Sequence[float] | None = None,
    min_weight: float = 0.0,
) -> torch.Tensor:
    """(N, G*G) float32: the bake weight each of the views of ``gbuf`` puts on each texel of a G grid
    (the splat of its pixels' ``|cos|^power`` weights through bilinear taps; pixels at or under
    ``min_weight`` left out)."""
    w = view_weights(gbuf.normal, gbuf.mask, gbuf.view_dirs, power=power, view_weight=view_weight)
    if min_weight > 0:
        w = torch.where(w > min_weight, w, 0.0)
    out = torch.zeros(gbuf.num_views, size * size)
    for i in range(gbuf.num_views):
        sel = w[i] > 0
        if bool(sel.any()):
            out[i] = splat(w[i][sel][None], taps(gbuf.uv[i][sel], size, "bilinear"))[0]
    return out


def seen_by(weights: torch.Tensor) -> torch.Tensor:
    """(G*G,) bool texels that one of the views of (N, G*G) ``weights`` sees (the bake's threshold)."""
    return (weights > 1e-6).any(0) if len(weights) else torch.zeros(weights.shape[-1], dtype=torch.bool)


def candidate_cameras(count: int, job_cameras: Sequence[Camera]) -> list[Camera]:
    """``count`` Fibonacci directions over the whole sphere, then the job's own views."""
    return [camera_from_direction(d) for d in fibonacci_directions(count)] + list(job_cameras)


def chart_cells(glctx: GLContext, mesh: Mesh, size: int) -> torch.Tensor:
    """(G*G,) bool cells of the G grid inside the UV charts of ``mesh``'s valid faces."""
    return rasterize_uv(glctx, mesh.uv, mesh.faces[mesh.valid_faces()], size).mask.reshape(-1)


def measure_visibility(
    glctx: GLContext,
    mesh: Mesh,
    candidates: list[Camera],
    resolution: int,
    size: int,
    power: float,
    min_cos: float = 0.0,
) -> Visibility:
    """Rasterize every candidate (``RASTER_CHUNK`` at a time) at ``resolution`` and keep each one's texel
    weights on a ``size`` grid of ``mesh``'s UVs (the diffusion's atlas), inside its charts. A texel
    counts as visible where some candidate sees it at more than ``min_cos``."""
    verts, valid = mesh.normalized_vertices(), mesh.valid_faces()
    charts = chart_cells(glctx, mesh, size)
    floor = min_cos**power if power > 0 else 0.0
    weight = torch.zeros(len(candidates), size * size, dtype=torch.float16)
    for a in range(0, len(candidates), RASTER_CHUNK):
        chunk = candidates[a : a + RASTER_CHUNK]
        gbuf = rasterize(glctx, verts, mesh.faces, chunk, resolution, uv=mesh.uv, face_mask=valid)
        w = texel_weights(gbuf, size, power, min_weight=floor) * charts
        # a weight under fp16's range still marks the texel seen
        weight[a : a + len(chunk)] = torch.where(w > 1e-6, w.clamp(1e-4, 6e4), 0.0).half()
    return Visibility(size, candidates, weight, (weight > 0).any(0))


def frame_view(
    glctx: GLContext, mesh: Mesh, camera: Camera, unseen: torch.Tensor, resolution: int, size: int
) -> Camera:
    """Zoom ``camera`` (orthographic, centred on the origin) onto the pixels that show ``unseen``
    texels: the square around them with :data:`ZOOM_MARGIN` of context, at most :data:`MAX_ZOOM` times
    closer. More of the view's pixels then land on the hole (detail), and its known border stays in the
    frame (context for the blending)."""
    gbuf = rasterize(
        glctx,
        mesh.normalized_vertices(),
        mesh.faces,
        [camera],
        resolution,
        uv=mesh.uv,
        face_mask=mesh.valid_faces(),
    )
    w = view_weights(gbuf.normal, gbuf.mask, gbuf.view_dirs)[0]
    sel = w > 0
    texel = taps(gbuf.uv[0][sel], size, "nearest").index[:, 0]
    new = torch.zeros_like(sel)
    new[sel] = unseen[texel]
    if not bool(new.any()):
        return camera
    rows, cols = torch.nonzero(new, as_tuple=True)
    res = float(resolution)
    # pixel centres in [-1, 1] image coordinates (x right, y up)
    x0, x1 = (cols.min().item() + 0.5) / res * 2 - 1, (cols.max().item() + 0.5) / res * 2 - 1
    y0, y1 = 1 - (rows.max().item() + 0.5) / res * 2, 1 - (rows.min().item() + 0.5) / res * 2
    half = max(x1 - x0, y1 - y0) / 2 * (1 + ZOOM_MARGIN) + 4.0 / res
    half = min(1.0, max(half, 1.0 / MAX_ZOOM))
    if half > 0.9:  # hardly a zoom: keep the full view, centred
        return camera
    cx, cy = (x0 + x1) / 2 * camera.half_extent, (y0 + y1) / 2 * camera.half_extent
    right, up = np.asarray(camera.right), np.asarray(camera.up)
    center = tuple(float(v) for v in cx * right + cy * up)
    return replace(camera, half_extent=camera.half_extent * half, center=center, framing="zoom")  # type: ignore[arg-type]


def plan_fill(
    glctx: GLContext,
    mesh: Mesh,
    visibility: Visibility,
    seen: torch.Tensor,
    *,
    cap: int,
    target: float,
    resolution: int,
    power: float,
) -> FillPlan:
    """Pick fill views greedily from the candidates: each pick maximizes the bake weight of the visible
    texels not seen yet; stop at ``target`` (share of visible texels seen), at ``cap`` views, or when a
    pick would add under :data:`MIN_GAIN`. Each pick is framed (:func:`frame_view`) and what the framed
    view really sees is what it adds."""
    size = visibility.size
    visible = visibility.visible
    total = max(1, visibility.count)
    seen = seen & visible
    start = seen.clone()
    cams: list[Camera] = []
    added: list[int] = []
    reason = "off" if cap <= 0 else "cap"
    if cap > 0 and int(seen.sum()) / total >= target:
        reason = "target"
    used = torch.zeros(len(visibility.candidates), dtype=torch.bool)
    verts, valid = mesh.normalized_vertices(), mesh.valid_faces()
    while cap > 0 and len(cams) < cap and reason == "cap":
        unseen = visible & ~seen
        gain = visibility.weight[:, unseen].float().sum(1)
        gain[used] = -1.0
        best = int(gain.argmax())
        counts = int(((visibility.weight[best] > 0) & unseen).sum())
        if gain[best] < 0 or counts / total < MIN_GAIN:
            reason = "no_gain"
            break
        used[best] = True
        cam = replace(visibility.candidates[best], weight=1.0, framing="full", center=(0.0, 0.0, 0.0))
        cam = frame_view(glctx, mesh, cam, unseen, resolution, size)
        gbuf = rasterize(glctx, verts, mesh.faces, [cam], resolution, uv=mesh.uv, face_mask=valid)
        now = seen_by(texel_weights(gbuf, size, power)) & visible
        new = int((now & ~seen).sum())
        if new == 0:  # framed, it sees nothing new after all: not worth a diffusion
            continue
        added.append(new)
        seen = seen | now
        cams.append(cam)
        if int(seen.sum()) / total >= target:
            reason = "target"
    return FillPlan(cams, added, start, seen, reason)


FILL_INVERT_SHARE = 0.5


def fill_invert_steps(params: TextureParams) -> int:
    """The fill inversion's steps: ``FILL_INVERT_SHARE`` of the main one's. Its views start close to
    the main views (they were painted around their texture) and only their edges have to meet; each
    step is a decode and its backward per fill view, which would otherwise make the fill at its cap
    cost as much again as the main pass (docs/benchmarks.md, section 18.5)."""
    steps = int(params.invert_steps or 0)
    return max(1, round(steps * FILL_INVERT_SHARE)) if steps > 0 else 0


def soft_mask(known: torch.Tensor, radius: float, within: torch.Tensor | None = None) -> torch.Tensor:
    """(N, 1, H, W) float in [0, 1]: a hard (N, H, W) bool mask blurred by a Gaussian of ``radius`` pixels
    (sigma), exactly 1 well inside and 0 well outside, so a blend across its edge shows no seam. With
    ``within`` (N, H, W) bool (the mesh's pixels), the blur is normalized over it and 0 outside it, so
    the mask does not fade at the silhouette."""

    def blur(x: torch.Tensor) -> torch.Tensor:
        k = max(1, int(math.ceil(3 * radius)))
        t = torch.arange(-k, k + 1, dtype=torch.float32, device=x.device)
        g = torch.exp(-0.5 * (t / float(radius)) ** 2)
        g = g / g.sum()
        x = F.conv2d(F.pad(x, (k, k, 0, 0), mode="replicate"), g.view(1, 1, 1, -1))
        return F.conv2d(F.pad(x, (0, 0, k, k), mode="replicate"), g.view(1, 1, -1, 1))

    x = known[:, None].float()
    if radius <= 0:
        return x if within is None else x * within[:, None]
    if within is None:
        x = blur(x).clamp(0.0, 1.0)
    else:
        inside = within[:, None].float()
        x = torch.where(inside > 0, blur(x * inside) / blur(inside).clamp_min(1e-6), 0.0).clamp(0.0, 1.0)
    return torch.where(x > 0.999, 1.0, torch.where(x < 1e-3, 0.0, x))


def surface_agreement(
    glctx: GLContext,
    mesh: Mesh,
    texture: torch.Tensor,
    reference: Mesh,
    *,
    directions: int = 64,
    resolution: int = 256,
    tol: float = 0.1,
) -> float:
    """The share of exterior-visible surface whose colour is within ``tol`` (every channel) of the
    reference: ``mesh`` with ``texture`` (3, T, T) and ``reference`` (its own materials) rendered unlit
    from ``directions`` Fibonacci cameras over the whole sphere, compared on the pixels both cover."""
    from engine.geometry.render import render_textured

    cams = [camera_from_direction(d) for d in fibonacci_directions(directions)]
    out = render_textured(glctx, mesh, cams, resolution, texture=texture, lit=False)
    ref = render_textured(glctx, reference, cams, resolution, lit=False)
    verts = mesh.normalized_vertices()
    on = rasterize(glctx, verts, mesh.faces, cams, resolution, face_mask=mesh.valid_faces()).mask
    close = ((out - ref).abs().amax(1) <= tol) & on
    return float(close.sum()) / max(1, int(on.sum()))


def grid_weights(uv: torch.Tensor, weights: torch.Tensor, size: int) -> torch.Tensor:
    """(F, G*G) each view's bake weight splatted onto the visibility grid, from its uv (F, H, W, 2)
    and weights (F, H, W)."""
    out = torch.zeros(len(weights), size * size)
    for i in range(len(weights)):
        sel = weights[i] > 0
        if bool(sel.any()):
            out[i] = splat(weights[i][sel][None], taps(uv[i][sel], size, "bilinear"))[0]
    return out
