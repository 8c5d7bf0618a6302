"""An images job's uploaded mask (white: the shared region): a PNG or JPEG of at least 8 x 8 pixels,
read in full under the pixel cap, with a JPEG's scans counted on its bytes before it is decoded (a
progressive JPEG may repeat a scan thousands of times, each costing a pass over every pixel)."""

from __future__ import annotations

import os
import struct

from engine.errors import MeshError
from engine.meshdata import MeshLimits

MAX_JPEG_SCANS = 64  # a progressive JPEG has about 10 (libjpeg's default script: 10 for colour)


def jpeg_scans(data: bytes) -> int:
    """The start-of-scan markers of a JPEG, walked segment by segment (entropy-coded data skipped)."""
    if data[:2] != b"\xff\xd8":
        raise ValueError("not a JPEG")
    at, scans = 2, 0
    while at + 4 <= len(data):
        if data[at] != 0xFF:
            raise ValueError("a broken JPEG segment")
        marker = data[at + 1]
        if marker == 0xD9:  # end of image
            break
        if marker == 0xFF or 0xD0 <= marker <= 0xD7 or marker == 0x01:  # fill or markers with no length
            at += 1 if marker == 0xFF else 2
            continue
        (length,) = struct.unpack(">H", data[at + 2 : at + 4])
        at += 2 + length
        if marker == 0xDA:  # a scan: its entropy-coded data runs to the next real marker
            scans += 1
            at = next_marker(data, at)
    return scans


def next_marker(data: bytes, at: int) -> int:
    """The offset of the first marker at or after ``at`` in entropy-coded data (a stuffed FF 00 and
    the restart markers FF D0-D7 belong to the data)."""
    while True:
        at = data.find(b"\xff", at)
        if at < 0 or at + 1 >= len(data):
            return len(data)
        if data[at + 1] == 0x00 or 0xD0 <= data[at + 1] <= 0xD7:
            at += 2
            continue
        return at


def check_mask(path: str | os.PathLike[str], *, limits: MeshLimits) -> None:
    """Read the mask at ``path`` in full, or raise :class:`MeshError` with the upload's code:
    ``image_too_large`` (over ``limits.max_image_pixels``, or a JPEG of more than
    :data:`MAX_JPEG_SCANS` scans) or ``unsupported_media_type``."""
    from PIL import Image, UnidentifiedImageError

    cap = limits.max_image_pixels
    try:
        with open(path, "rb") as fh:
            data = fh.read()
        with Image.open(path) as im:
            if im.format not in ("PNG", "JPEG") or min(im.size) < 8:
                raise ValueError(f"a {im.format} image of {im.size[0]} x {im.size[1]} pixels")
            if im.size[0] * im.size[1] > cap:
                raise MeshError(
                    f"the mask is {im.size[0]} x {im.size[1]} pixels; the limit is {cap} pixels",
                    code="image_too_large",
                )
            if im.format == "JPEG":
                scans = jpeg_scans(data)
                if scans > MAX_JPEG_SCANS:
                    raise MeshError(
                        f"the mask is a JPEG of {scans} scans; at most {MAX_JPEG_SCANS} are read",
                        code="image_too_large",
                    )
            im.load()
    except MeshError:
        raise
    except Image.DecompressionBombError:
        raise MeshError(f"the mask has more than {cap} pixels", code="image_too_large") from None
    except ValueError as exc:
        raise MeshError(
            f"the mask must be a PNG or JPEG of at least 8 x 8 pixels, not {exc}",
            code="unsupported_media_type",
        ) from None
    except (UnidentifiedImageError, OSError, SyntaxError) as exc:
        raise MeshError(
            f"the mask must be a PNG or JPEG image; it cannot be decoded ({type(exc).__name__})",
            code="unsupported_media_type",
        ) from None
