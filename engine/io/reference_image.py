"""Reading a concept-art reference image (no torch: the API's validation child runs it too): its
format, sides and pixels, and a JPEG's scans, are checked on its bytes before the decode; its subject
is its alpha where it has one, else what differs from the colour of its border."""

from __future__ import annotations

import io
import os

import numpy as np

from engine.errors import MeshError
from engine.io.mask import MAX_JPEG_SCANS, jpeg_scans
from engine.meshdata import MeshLimits
from engine.params import REFERENCE_WORK_SIDE

MAX_SIDE = 4096  # pixels a side of a reference image
MIN_SIDE = 16
FORMATS = ("PNG", "JPEG", "WEBP")
KEY_TOLERANCE = 0.08  # a pixel this far (max over channels) from the border's colour is the subject


class ReferenceError(MeshError):
    """A reference image that cannot be used: unreadable, too large, without a subject, not sent."""

    code = "reference_unreadable"


def read_reference_bytes(data: bytes, max_pixels: int, what: str = "the reference") -> np.ndarray:
    """(H, W, 4) uint8 RGBA of a PNG, JPEG or WebP, or :class:`ReferenceError` with its code
    (``reference_unreadable``, ``image_too_large``) before anything large is decoded. An image past
    :data:`engine.params.REFERENCE_WORK_SIDE` a side is reduced to it (its aspect kept): the views it
    is painted into are smaller, and six references at the 4096 px limit would otherwise hold 400 MB."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(io.BytesIO(data)) as im:
            if im.format not in FORMATS:
                raise ReferenceError(f"{what} is a {im.format} image; references are PNG, JPEG or WebP")
            w, h = im.size
            if min(w, h) < MIN_SIDE:
                raise ReferenceError(
                    f"{what} is {w} x {h} pixels; a reference has at least {MIN_SIDE} a side"
                )
            if max(w, h) > MAX_SIDE or w * h > max_pixels:
                raise ReferenceError(
                    f"{what} is {w} x {h} pixels; a reference has at most {MAX_SIDE} a side and "
                    f"{max_pixels} in all",
                    code="image_too_large",
                )
            if im.format == "JPEG" and jpeg_scans(data) > MAX_JPEG_SCANS:
                raise ReferenceError(
                    f"{what} is a JPEG of more than {MAX_JPEG_SCANS} scans", code="image_too_large"
                )
            rgba = im.convert("RGBA")
            if max(w, h) > REFERENCE_WORK_SIDE:
                rgba.thumbnail((REFERENCE_WORK_SIDE, REFERENCE_WORK_SIDE), Image.Resampling.BOX)
            return np.asarray(rgba, dtype=np.uint8)
    except (UnidentifiedImageError, OSError, ValueError, Image.DecompressionBombError) as exc:
        raise ReferenceError(f"{what} cannot be read as an image: {exc}") from None


def subject_mask(rgba: np.ndarray) -> np.ndarray:
    """(H, W) bool: the image's subject, its alpha where it has one, else what differs from the colour
    of its border (a plain background). ``reference_empty`` when nothing is left."""
    alpha = rgba[..., 3]
    if (alpha < 250).mean() > 0.01:
        mask = alpha >= 128
    else:
        rgb = rgba[..., :3]
        border = np.concatenate([rgb[0], rgb[-1], rgb[:, 0], rgb[:, -1]])
        key = np.median(border.astype(np.float32), axis=0)
        mask = np.zeros(rgb.shape[:2], dtype=bool)
        for c in range(3):  # a channel at a time: no float copy of the whole image
            mask |= np.abs(rgb[..., c].astype(np.int16) - int(round(key[c]))) > KEY_TOLERANCE * 255
    if mask.mean() < 0.005:
        raise ReferenceError("a reference shows no subject (its mask is empty)", code="reference_empty")
    return mask


def check_reference(path: str | os.PathLike[str], *, limits: MeshLimits) -> None:
    """The API's check of an uploaded reference, in its validation child: readable under the pixel
    cap, with a subject; raises :class:`ReferenceError` with its code."""
    with open(path, "rb") as fh:
        data = fh.read(64 * 2**20 + 1)
    subject_mask(read_reference_bytes(data, limits.max_image_pixels))
