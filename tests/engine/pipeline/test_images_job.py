"""One images job, the CLI's and the worker's: the run, its two artifacts and its manifest."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from PIL import Image

from engine.backends.tiny import load_tiny
from engine.pipeline.images import ImagesParams, center_crop_mask, consistent_images
from engine.pipeline.images_job import read_mask, run_images_job


@pytest.fixture(scope="module")
def tiny():
    return load_tiny(seed=0, depth=False)


def test_the_job_writes_the_grid_and_the_manifest_of_the_run(tiny, tmp_path):
    params = ImagesParams(prompts=("a jungle", "gears"), steps=2, resolution=128, seed=1)
    stages = []
    job = run_images_job(
        tiny, params, out_dir=tmp_path / "out", progress=lambda s, i, n: stages.append((s, i, n))
    )
    assert job.artifacts == ("grid.png", "manifest.json")
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["grid.png", "manifest.json"]
    alone = consistent_images(tiny, params, center_crop_mask(128, params.crop()))
    assert torch.equal(job.images, alone)  # the job is Alg. 1 on the centred square, nothing more
    written = json.loads((tmp_path / "out" / "manifest.json").read_text())
    assert written == json.loads(json.dumps(job.manifest, default=str))
    assert list(written) == ["kind", "model", "params", "warnings", "memory"]
    assert written["params"] == params.model_dump(mode="json") and written["warnings"] == []
    assert stages[-2:] == [("export", 0, 1), ("export", 1, 1)]
    with Image.open(tmp_path / "out" / "grid.png") as grid:
        assert grid.height > 128 and grid.width > 2 * 128


def test_the_manifest_records_what_the_caller_gives_in_its_place(tiny, tmp_path):
    params = ImagesParams(prompts=("a cat",), steps=1, resolution=128)
    submitted = {**params.model_dump(mode="json"), "model": "auto"}
    job = run_images_job(
        tiny, params, out_dir=tmp_path, manifest={"params": submitted, "warnings": ("no t2i model",)}
    )
    written = json.loads((tmp_path / "manifest.json").read_text())
    assert list(written) == ["kind", "model", "params", "warnings", "memory"]
    assert written["params"] == submitted and written["warnings"] == job.warnings == ["no t2i model"]


def test_a_mask_file_is_white_for_the_shared_region(tmp_path):
    picture = np.zeros((32, 32), np.uint8)
    picture[8:24, 8:24] = 255
    Image.fromarray(picture).save(tmp_path / "mask.png")
    assert torch.equal(read_mask(tmp_path / "mask.png", 64), center_crop_mask(64, 32))
