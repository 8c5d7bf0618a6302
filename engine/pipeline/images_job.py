"""One images job (Alg. 1) run from its parameters, for the CLI and the worker alike: the memory budget,
the run and the job's artifacts (``grid.png``, ``manifest.json``). The caller loads the backend and
gives its warnings."""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import torch

from engine.backends.base import DiffusionBackend
from engine.chunks import MemoryBudget
from engine.params import ImagesParams
from engine.pipeline.images import center_crop_mask, consistent_images
from engine.pipeline.progress import CancelCheck, Progress


@dataclass(frozen=True)
class ImagesJobResult:
    """What an images job made: its images, its manifest (as written) and the files it wrote."""

    images: torch.Tensor  # (N, 3, H, W) in [0, 1]
    manifest: dict
    artifacts: tuple[str, ...]  # the names written into the job's folder, in the order written

    @property
    def warnings(self) -> list[str]:
        """What the run's owner should know (the manifest's ``warnings``)."""
        return self.manifest["warnings"]


def read_mask(path: str | os.PathLike[str], resolution: int) -> torch.Tensor:
    """(H, W) bool from an image file: white (gray > 127) is the shared region, resized (nearest) to
    ``resolution``."""
    import numpy as np
    from PIL import Image

    with Image.open(path) as im:
        gray = im.convert("L").resize((resolution, resolution), Image.NEAREST)
    return torch.from_numpy(np.asarray(gray) > 127)


def run_images_job(
    backend: DiffusionBackend,
    params: ImagesParams,
    *,
    out_dir: str | os.PathLike[str],
    mask: torch.Tensor | None = None,
    memory_budget: str | None = None,
    progress: Progress | None = None,
    should_cancel: CancelCheck | None = None,
    manifest: Mapping[str, object] | None = None,
) -> ImagesJobResult:
    """Run Alg. 1 with ``backend`` under a fresh memory budget on its device (``memory_budget``: "auto",
    a size such as "6GiB", or None for auto) and write ``grid.png`` and ``manifest.json`` into
    ``out_dir``. ``mask``: (H, W) bool at the resolution (:func:`read_mask`), else the centred square of
    ``params.crop()``. ``manifest``: what the manifest records over its own ``params`` (``params``'
    dump) and ``warnings`` (none): the backend loader's warnings, the parameters as submitted."""
    from engine.geometry.render import grid
    from engine.io.png import atomic_write, png_bytes

    report = progress or (lambda stage, step, total: None)
    if mask is None:
        mask = center_crop_mask(params.resolution, params.crop())
    memory = MemoryBudget.for_device(backend.device, memory_budget)
    images = consistent_images(
        backend, params, mask, progress=report, should_cancel=should_cancel, memory=memory
    )
    report("export", 0, 1)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write(out / "grid.png", png_bytes(grid(images, columns=len(images))))
    record = {
        "kind": "images",
        "model": backend.describe(),
        "params": params.model_dump(mode="json"),
        "warnings": [],
        "memory": memory.report(),
    }
    record.update(manifest or {})  # the keys keep their places
    record["warnings"] = list(record["warnings"])
    atomic_write(out / "manifest.json", (json.dumps(record, indent=2, default=str) + "\n").encode())
    report("export", 1, 1)
    return ImagesJobResult(images, record, ("grid.png", "manifest.json"))
