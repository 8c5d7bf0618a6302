"""One job from its parameters (``run_texture_job``): what no chunking can shrink is checked against
the budget before any stage runs."""

from __future__ import annotations

import pytest

from engine.backends.tiny import load_tiny
from engine.errors import OverMemoryBudget
from engine.io.samples import torus
from engine.params import TextureParams
from engine.pipeline.context import JobContext
from engine.pipeline.job import run_texture_job


def test_a_job_over_its_budget_stops_before_any_stage_and_writes_nothing(glctx, tmp_path):
    stages = []
    params = TextureParams(prompt="x", steps=2, views=4, resolution=128, texture_size=2048)
    with pytest.raises(OverMemoryBudget, match="lower texture_size"):
        run_texture_job(
            torus(segments=8, rings=4, texture_size=8),
            JobContext.create(
                load_tiny(seed=0),
                glctx,
                params,
                memory_budget="64MiB",
                progress=lambda stage, step, total: stages.append(stage),
            ),
            out_dir=tmp_path,
            mesh_name="donut",
        )
    assert stages == [] and list(tmp_path.iterdir()) == []
