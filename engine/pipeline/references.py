"""Concept art for named views (the ``references`` parameter): each image is read under the caps, its
subject keyed (its alpha, else the border's colour), its view's exact orthographic camera added to the
job's, and the subject aligned to the mesh's silhouette from there (scale, offset and a small rotation
that maximise their overlap). Its pixels are then held in the denoising loop (known pixels, as a
``materials`` selection's kept parts are), so that the other views agree with it, and baked ahead of the
generated views where its view sees the surface, blending into them across a seam band."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from engine.backends.base import DiffusionBackend
from engine.geometry.cameras import Camera, camera_from_direction, direction_from_angles
from engine.geometry.raster import GLContext, rasterize, rasterize_uv
from engine.geometry.render import as_stored
from engine.geometry.scene_uv import ATLAS
from engine.io.reference_image import ReferenceError, read_reference_bytes, subject_mask
from engine.params import LookSpec, Reference
from engine.pipeline.selection import material_sources
from engine.pipeline.types import JobGeometry, KnownPixels

REFERENCE_WEIGHT = 20.0  # a reference pixel's bake weight against a generated view's at the same angle
SEAM_PX = 6  # the band (pixels at the view's resolution) across which the art blends into the views
SEAM_TEXELS = 6  # the band (texels) across which the references' bake blends into the look's
# a texel whose reference weight (its view's angle weight on the subject) reaches this takes the
# references' bake; grazing ones keep the generated views'
KEEP_WEIGHT = 0.25
ALIGN_SIDE = 128  # the resolution the alignment searches at; the IoU reported is at the view's own


class ReferenceMisaligned(ReferenceError):
    """A reference whose subject does not overlap the mesh's silhouette well enough after alignment;
    ``overlap`` is an (H, W, 3) uint8 picture of both (grey: the mesh, red: the image, yellow: both)."""

    code = "reference_misaligned"

    def __init__(self, message: str, overlap: np.ndarray) -> None:
        super().__init__(message)
        self.overlap = overlap


@dataclass(frozen=True)
class ReferenceImage:
    """One reference as read: its spec and its (H, W, 4) uint8 RGBA pixels."""

    spec: Reference
    rgba: np.ndarray


@dataclass(frozen=True)
class Alignment:
    """Where a reference's subject lands in its view: ``scale`` (its longer side, as a share of the
    view's width), ``offset`` (x, y as shares of the view's width, right and down), ``rotation_deg``
    (counter-clockwise), and ``iou``, its overlap with the silhouette."""

    scale: float
    offset: tuple[float, float]
    rotation_deg: float
    iou: float

    def as_dict(self) -> dict:
        return {
            "scale": round(self.scale, 4),
            "offset": [round(v, 4) for v in self.offset],
            "rotation_deg": round(self.rotation_deg, 2),
            "iou": round(self.iou, 4),
        }


@dataclass(frozen=True)
class AlignedReference:
    """A reference in its view: ``row`` (its camera among the job's), ``rgb`` (3, H, W) in [0, 1],
    ``mask`` (H, W) float, 1 on its subject where the mesh is, ramping to 0 across the seam band,
    and its :class:`Alignment`."""

    spec: Reference
    row: int
    rgb: torch.Tensor
    mask: torch.Tensor
    alignment: Alignment

    def applies_to(self, look: str) -> bool:
        return self.spec.look is None or self.spec.look == look


def read_reference(spec: Reference, data: bytes, max_pixels: int) -> ReferenceImage:
    """Check (format, sides, pixels, a JPEG's scans: all before the decode) and decode one reference."""
    return ReferenceImage(spec, read_reference_bytes(data, max_pixels, f"reference {spec.image!r}"))


def read_references(
    specs: tuple[Reference, ...], images: Mapping[str, bytes], max_pixels: int
) -> list[ReferenceImage]:
    """Every reference of the job, read; ``reference_missing`` for one whose image was not given."""
    out = []
    for spec in specs:
        if spec.image not in images:
            message = f"reference {spec.view!r} names the image {spec.image!r}, which was not sent"
            raise ReferenceError(message, code="reference_missing")
        out.append(read_reference(spec, images[spec.image], max_pixels))
    return out


def reference_cameras(refs: list[ReferenceImage]) -> list[Camera]:
    """Each reference's exact orthographic camera, labelled with its view."""
    cams = []
    for ref in refs:
        cam = camera_from_direction(direction_from_angles(*ref.spec.angles()))
        cams.append(Camera(**{**cam.__dict__, "label": f"reference {ref.spec.view}"}))
    return cams


def _grid(
    size: int, shape: tuple[int, int], scale: float, offset: tuple[float, float], rot: float
) -> torch.Tensor:
    """(1, size, size, 2) sampling grid: for each view pixel, where it falls in the reference image
    (grid_sample's coordinates), for the forward map p_view = scale * R(rot) * p_ref + offset in view
    units ([-1, 1] across the view's width; the reference's longer side spans [-1, 1] at scale 1)."""
    h, w = shape
    side = max(h, w)
    coords = (torch.arange(size, dtype=torch.float64) + 0.5) / size * 2.0 - 1.0
    yy, xx = torch.meshgrid(coords, coords, indexing="ij")
    c, s = math.cos(math.radians(rot)), math.sin(math.radians(rot))
    px, py = (xx - 2.0 * offset[0]) / scale, (yy - 2.0 * offset[1]) / scale
    rx, ry = c * px + s * py, -s * px + c * py  # the inverse rotation (image y runs down)
    return torch.stack([rx * side / w, ry * side / h], dim=-1)[None].float()


def warp(
    image: torch.Tensor, size: int, scale: float, offset: tuple[float, float], rot: float
) -> torch.Tensor:
    """(C, h, w) image -> (C, size, size) in the view; 0 outside it."""
    grid = _grid(size, tuple(image.shape[-2:]), scale, offset, rot)
    return F.grid_sample(
        image[None].float(), grid, mode="bilinear", padding_mode="zeros", align_corners=False
    )[0]


def _iou(a: torch.Tensor, b: torch.Tensor) -> float:
    union = float((a | b).sum())
    return float((a & b).sum()) / union if union else 0.0


def _moments(mask: torch.Tensor, extent_x: float, extent_y: float) -> tuple[float, float, float]:
    """(area, centre x, centre y) of a bool mask in units where it spans [-extent, extent]."""
    h, w = mask.shape
    ys, xs = torch.nonzero(mask, as_tuple=True)
    cx = float(((xs.double() + 0.5) / w * 2 - 1).mean()) * extent_x
    cy = float(((ys.double() + 0.5) / h * 2 - 1).mean()) * extent_y
    return float(mask.sum()) / (h * w) * 4 * extent_x * extent_y, cx, cy


def align(subject: torch.Tensor, silhouette: torch.Tensor) -> Alignment:
    """The scale, offset and rotation (within 10 degrees) that put ``subject`` (h, w bool, the
    reference's) on ``silhouette`` (S, S bool, the mesh from that view) with the most overlap: the
    moments' fit, then a coordinate search at :data:`ALIGN_SIDE`."""
    h, w = subject.shape
    side = max(h, w)
    area_r, cx_r, cy_r = _moments(subject, w / side, h / side)
    area_s, cx_s, cy_s = _moments(silhouette, 1.0, 1.0)
    scale = math.sqrt(area_s / max(area_r, 1e-9))
    state = [math.log(scale), (cx_s - scale * cx_r) / 2, (cy_s - scale * cy_r) / 2, 0.0]
    small = (
        F.interpolate(silhouette[None, None].float(), size=(ALIGN_SIDE, ALIGN_SIDE), mode="area")[0, 0] > 0.5
    )
    src = subject[None].float()

    def score(x: list[float]) -> float:
        warped = warp(src, ALIGN_SIDE, math.exp(x[0]), (x[1], x[2]), x[3])[0] > 0.5
        return _iou(warped, small)

    best = score(state)
    steps = [0.08, 0.03, 0.03, 3.0]
    for _ in range(5):
        improved = True
        while improved:
            improved = False
            for k in range(4):
                for sign in (1.0, -1.0):
                    trial = list(state)
                    trial[k] += sign * steps[k]
                    trial[3] = max(-10.0, min(10.0, trial[3]))
                    value = score(trial)
                    if value > best + 1e-6:
                        state, best, improved = trial, value, True
        steps = [s / 2 for s in steps]
    full = warp(src, silhouette.shape[-1], math.exp(state[0]), (state[1], state[2]), state[3])[0] > 0.5
    return Alignment(math.exp(state[0]), (state[1], state[2]), state[3], _iou(full, silhouette))


def overlap_picture(subject: torch.Tensor, silhouette: torch.Tensor) -> np.ndarray:
    """(S, S, 3) uint8: the mesh grey, the image red, both yellow."""
    out = np.zeros((*silhouette.shape, 3), np.uint8)
    s, m = silhouette.numpy(), subject.numpy()
    out[s] = (120, 120, 120)
    out[m] = (220, 40, 40)
    out[s & m] = (230, 210, 40)
    return out


def seam_ramp(hard: torch.Tensor, band: int = SEAM_PX) -> torch.Tensor:
    """(H, W) float: 1 well inside ``hard``, falling across ``band`` pixels to its edge, 0 outside."""
    k = 2 * band + 1
    inside = F.avg_pool2d(hard[None, None].float(), k, stride=1, padding=band, count_include_pad=True)[0, 0]
    return (torch.clamp((inside - 0.5) * 2.0, 0.0, 1.0) * hard).float()


def align_references(
    refs: list[ReferenceImage],
    silhouettes: torch.Tensor,
    first_row: int,
    min_iou: float,
    paintable: torch.Tensor | None = None,
) -> list[AlignedReference]:
    """Each reference aligned in its view (``silhouettes``: (R, S, S) bool, the mesh from each
    reference's camera, whose rows start at ``first_row`` among the job's). ``paintable`` (R, S, S)
    bool limits what a reference paints (a ``materials`` selection's chosen parts). Raises
    :class:`ReferenceMisaligned` below ``min_iou``."""
    out = []
    size = silhouettes.shape[-1]
    for i, ref in enumerate(refs):
        subject = torch.from_numpy(subject_mask(ref.rgba))
        found = align(subject, silhouettes[i])
        scale = found.scale
        placed = warp(subject[None].float(), size, scale, found.offset, found.rotation_deg)[0] > 0.5
        if found.iou < min_iou:
            raise ReferenceMisaligned(
                f"reference {ref.spec.view!r} ({ref.spec.image}) overlaps the mesh's silhouette from that "
                f"view by {found.iou:.2f} (IoU) at best, under reference_min_iou {min_iou:.2f}: is it "
                "this object, seen from this view?",
                overlap_picture(placed, silhouettes[i]),
            )
        rgb = torch.from_numpy(ref.rgba[..., :3].copy()).permute(2, 0, 1).float() / 255.0
        rgb = warp(rgb, size, scale, found.offset, found.rotation_deg).clamp(0, 1)
        hard = placed & silhouettes[i]
        if paintable is not None:
            hard &= paintable[i]
        out.append(AlignedReference(ref.spec, first_row + i, rgb, seam_ramp(hard), found))
    return out


def place_references(
    geometry: JobGeometry, refs: list[ReferenceImage], first_row: int, min_iou: float
) -> list[AlignedReference]:
    """The job's references aligned in their views (their cameras are the job's from ``first_row``
    on), painting only a ``materials`` selection's chosen faces where there is one."""
    if not refs:
        return []
    buf = geometry.img_buf
    paintable = None
    if geometry.selection.faces is not None:
        chosen = torch.from_numpy(geometry.selection.faces)
        face = buf.face_id[first_row:]
        paintable = (face >= 0) & chosen[face.clamp_min(0)]
    return align_references(refs, buf.mask[first_row:], first_row, min_iou, paintable)


def reference_known(
    backend: DiffusionBackend, aligned: list[AlignedReference], looks: list[LookSpec], views: int, latent: int
) -> KnownPixels:
    """The references as known pixels of every look's ``views`` rows (L x N), at latent resolution:
    each look holds the references that are its own (or every look's)."""
    device = backend.device
    c = backend.latent_channels
    latents = torch.zeros(len(looks) * views, c, latent, latent, device=device)
    mask = torch.zeros(len(looks) * views, 1, latent, latent, device=device)
    for ref in aligned:
        image = (ref.rgb * (ref.mask > 0) + 0.5 * (ref.mask <= 0)).to(device)
        with torch.no_grad():
            z = backend.encode(image[None]).float()
        z = F.interpolate(z, size=(latent, latent), mode="area") if z.shape[-1] != latent else z
        m = F.interpolate(ref.mask[None, None].to(device), size=(latent, latent), mode="area")
        for j, look in enumerate(looks):
            if ref.applies_to(look.name):
                latents[j * views + ref.row] = z[0]
                mask[j * views + ref.row] = m[0]
    return KnownPixels(latents, mask)


def merge_known(first: KnownPixels | None, second: KnownPixels) -> KnownPixels:
    """``first``'s known pixels (a selection's kept parts: they win where both are known), then
    ``second``'s, over the same L x N rows (``first`` may hold N rows for every look)."""
    if first is None:
        return second
    lat, msk = first.latents, first.mask
    rows = second.latents.shape[0]
    lat = lat.repeat(rows // lat.shape[0], 1, 1, 1) if lat.shape[0] < rows else lat
    msk = msk.repeat(rows // msk.shape[0], 1, 1, 1) if msk.shape[0] < rows else msk
    mask = msk + (1.0 - msk) * second.mask
    latents = torch.where(msk > 0, lat, second.latents)
    return KnownPixels(latents, mask)


def with_references(
    views: torch.Tensor, weights: torch.Tensor, aligned: list[AlignedReference], look: str
) -> tuple[torch.Tensor, torch.Tensor]:
    """The look's decoded views (N, 3, H, W) and bake weights (N, H, W) with each of its references'
    own pixels in its view, weighted :data:`REFERENCE_WEIGHT` times, blended across the seam band."""
    views, weights = views.clone(), weights.clone()
    for ref in aligned:
        if not ref.applies_to(look):
            continue
        m = ref.mask.to(views.device)
        views[ref.row] = m * ref.rgb.to(views.device) + (1.0 - m) * views[ref.row]
        w = ref.mask.to(weights.device)
        weights[ref.row] = weights[ref.row] * (1.0 + (REFERENCE_WEIGHT - 1.0) * w)
    return views, weights


def overlay_references(
    texture: torch.Tensor, aligned: list[AlignedReference], geometry: JobGeometry, look: str
) -> tuple[torch.Tensor, torch.Tensor]:
    """The look's (3, T, T) texture with its references' own bake wherever their views see the surface
    at a good angle (:data:`KEEP_WEIGHT`), blended into the generated bake across :data:`SEAM_TEXELS`
    beyond it; and the (T, T) float share each texel took from the references."""
    mine = [ref for ref in aligned if ref.applies_to(look)]
    if not mine:
        return texture, torch.zeros(texture.shape[-2:])
    rows = [ref.row for ref in mine]
    weights = geometry.img_w[rows].cpu() * torch.stack([(ref.mask > 0).float() for ref in mine])
    images = torch.stack([ref.rgb for ref in mine])
    return blend_own_bake(texture, images, geometry.img_buf.uv[rows], weights, geometry.charts)


def overlay_scene_references(
    glctx: GLContext,
    textures: dict[int, torch.Tensor],
    atlas: torch.Tensor | None,
    aligned: list[AlignedReference],
    geometry: JobGeometry,
    look: str,
) -> tuple[dict[int, torch.Tensor], torch.Tensor | None]:
    """A scene's (or a multi-material OBJ's) finished textures (3, T, T) uint8, per material and its
    atlas (:func:`engine.pipeline.bake.bake_scene`), with the look's references' own bake in their own
    UVs (``geometry.scene_uv``), as :func:`overlay_references` does for the job's texture. Materials
    sharing one texture are overlaid once, over all their faces."""
    mesh, plan = geometry.source, geometry.scene_uv
    mine = [ref for ref in aligned if ref.applies_to(look)]
    if not mine or (not textures and atlas is None):
        return textures, atlas
    rows = [ref.row for ref in mine]
    f = mesh.num_faces
    valid = mesh.valid_faces()
    corners = np.arange(3 * f, dtype=np.int64).reshape(f, 3)
    uv = plan.corner_uv.reshape(-1, 2)
    verts = mesh.normalized_vertices()[mesh.faces].reshape(-1, 3)
    cams = [geometry.cameras[r] for r in rows]
    buf = rasterize(glctx, verts, corners, cams, mine[0].rgb.shape[-1], uv=uv, face_mask=valid)
    seen = geometry.img_w[rows].cpu() * torch.stack([(ref.mask > 0).float() for ref in mine])
    images = torch.stack([ref.rgb for ref in mine])

    def overlaid(tex: torch.Tensor, faces: np.ndarray) -> torch.Tensor:
        pick = torch.from_numpy(faces)[buf.face_id.clamp_min(0)] & (buf.face_id >= 0)
        w = seen * pick.float()
        if not bool((w > 0).any()):
            return tex
        charts = rasterize_uv(glctx, uv, corners[faces], tex.shape[-1]).mask
        blended, _ = blend_own_bake(tex.float() / 255.0, images, buf.uv, w, charts)
        return as_stored(blended)

    _, faces_of, _ = material_sources(mesh, plan, None)
    groups: dict[int, list[int]] = {}  # one entry per texture object: a shared one once
    for m, tex in textures.items():
        groups.setdefault(id(tex), []).append(m)
    out = dict(textures)
    for members in groups.values():
        faces = np.logical_or.reduce([faces_of(m) & valid & (plan.face_target == m) for m in members])
        new = overlaid(textures[members[0]], faces)
        out.update({m: new for m in members})
    if atlas is not None:
        atlas = overlaid(atlas, valid & (plan.face_target == ATLAS))
    return out, atlas


def blend_own_bake(
    texture: torch.Tensor, images: torch.Tensor, uv: torch.Tensor, weights: torch.Tensor, charts: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """``texture`` (3, T, T) float with the plain bake of ``images`` (R, 3, H, W) through their ``uv``
    (R, H, W, 2) and ``weights`` (R, H, W) wherever their total weight reaches :data:`KEEP_WEIGHT`,
    ramping into ``texture`` across :data:`SEAM_TEXELS` beyond; ``charts`` (T, T) bool. Also the
    (T, T) float share each texel took from the images."""
    from engine.geometry.bake import fit_texture
    from engine.geometry.project import backproject

    size = texture.shape[-1]
    own = fit_texture(images, uv, weights, size, chart_mask=charts).texture.to(texture)
    total = backproject(torch.zeros(len(images), 1, *uv.shape[1:3]), uv, weights, size, "nearest").weight
    hard = (total >= KEEP_WEIGHT).float()[None, None]
    gap = math.ceil(size / uv.shape[1])  # texels between two pixels' taps: closed over
    hard = F.max_pool2d(hard, 2 * gap + 1, stride=1, padding=gap) * charts.float()[None, None]
    k = 2 * SEAM_TEXELS + 1
    # 1 on what the references see well, ramping to 0 over the band outside it: the art comes back
    # exactly where it showed the surface, and the blend is taken from the generated side
    keep = (2.0 * F.avg_pool2d(hard, k, stride=1, padding=SEAM_TEXELS)).clamp(max=1.0)[0, 0].to(texture)
    return keep * own + (1.0 - keep) * texture, keep.cpu()
