"""The GPU benchmark's smoke run: the script that measures the first GPU run must not rot unseen."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.slow
def test_the_gpu_benchmark_smoke_run_writes_its_report(tmp_path):
    out = tmp_path / "report.json"
    cmd = [sys.executable, str(ROOT / "bench" / "gpu_sd2_full.py"), "--smoke", "--runs", "standard:8,draft"]
    proc = subprocess.run([*cmd, "--out", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(out.read_text())
    assert report["smoke"] and report["failures"] == [] and report["dtype"] == "float32"
    assert [r["run"] for r in report["runs"]] == ["standard:8", "draft"]
    for run in report["runs"]:
        # the worker's configuration: full inversion steps (no early stop), the budget's record
        assert run["params"]["invert_tol"] == 0.0
        assert run["inversion"]["steps_run"] == run["params"]["invert_steps"] == 1
        assert run["memory"]["budget_bytes"] > 0 and set(run["memory"]["stages"]) >= {
            "unet",
            "decode",
            "invert",
        }
        assert run["wall_s"] > 0 and run["seconds"]["diffuse"] > 0
    assert report["runs"][0]["params"]["views"] == 8 and report["runs"][1]["params"]["quality"] == "draft"
    # standard runs the fill stage (its visibility at least); draft turns it off
    standard = report["runs"][0]
    assert standard["fill"]["visible_coverage"] is not None and standard["seconds"]["fill"] > 0
    assert report["runs"][1]["fill"]["views"] == 0 and report["runs"][1]["seconds"]["fill"] == 0
