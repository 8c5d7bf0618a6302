"""Texture images as files: PNG encoding (once per texture, however many outputs hold it) and writes
that a reader never sees half done."""

from __future__ import annotations

import io
import os
import weakref
from pathlib import Path

import numpy as np
import torch

from engine.geometry.render import tensor_to_image


def texture_image(texture: torch.Tensor | np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 from a (3, T, T) float tensor in [0, 1] or uint8, (H, W) from a (1, T, T) one
    (or pass an image through)."""
    if isinstance(texture, torch.Tensor):
        image = tensor_to_image(texture)
        return image[..., 0] if image.shape[-1] == 1 else image
    return np.asarray(texture, np.uint8)[..., :3]


PNG_LEVEL = 3  # zlib level: 2.5x faster than PIL's 6 on a 4096² texture, 15 % larger (benchmarks §22)


def png_bytes(image: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.asarray(image, np.uint8)).save(buf, format="PNG", compress_level=PNG_LEVEL)
    return buf.getvalue()


ENCODED: dict[int, tuple[int, bytes]] = {}  # id of a texture tensor -> (its version, its PNG)


def texture_png(texture: torch.Tensor | np.ndarray) -> bytes:
    """The PNG of a (C, T, T) texture, encoded once however many outputs (GLB, zip, PNG, USDZ) hold
    the same tensor; the entry goes with the tensor."""
    if not isinstance(texture, torch.Tensor):
        return png_bytes(texture_image(texture))
    key, version = id(texture), texture._version
    hit = ENCODED.get(key)
    if hit is not None and hit[0] == version:
        return hit[1]
    data = png_bytes(texture_image(texture))
    if hit is None:
        weakref.finalize(texture, ENCODED.pop, key, None)
    ENCODED[key] = (version, data)
    return data


def atomic_write(path: str | os.PathLike[str], data: bytes) -> None:
    """Write then rename, so a reader never sees half a file."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_bytes(data)
    os.replace(tmp, path)
