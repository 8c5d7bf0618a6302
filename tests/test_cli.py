"""The meshtex command line, run as a user runs it (a subprocess of the installed console script)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from engine.samples import torus
from tests.engine.meshfiles import write_obj_bundle, zip_folder

ROOT = Path(__file__).resolve().parent.parent


def meshtex(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "worker.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )


def test_rebake_a_zip_bundle_writes_every_output(tmp_path):
    folder = tmp_path / "src"
    write_obj_bundle(torus(segments=32, rings=16, texture_size=128), folder)
    bundle = zip_folder(folder, tmp_path / "upload.zip")
    out = tmp_path / "out"
    proc = meshtex("rebake", str(bundle), "--out", str(out), "--resolution", "128", "--texture-size", "256")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["psnr_db"] >= 35.0 and summary["uv"] == "keep"
    for name in ("model.glb", "texture.png", "preview.png", "metrics.json"):
        assert (out / name).is_file(), name
    assert "[4/5] bake" in proc.stderr


def test_demo_is_the_main_job(tmp_path):
    out = tmp_path / "demo"
    proc = meshtex("demo", "--out", str(out), "--resolution", "128", "--texture-size", "256", "--views", "6")
    assert proc.returncode == 0, proc.stderr
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["uv"]["mode"] == "unwrap" and metrics["psnr_db"] >= 30.0
    assert len(metrics["views"]) == 6


@pytest.mark.parametrize(
    ("content", "code"),
    [
        (b"", "empty_file"),
        (b"\x00garbage" * 40, "unknown_format"),
        (b"v 0 0 0\nv 1 1 1\nv 2 2 2\nf 1 2 3\n", "zero_area"),
    ],
)
def test_bad_input_is_a_clear_error_without_traceback(tmp_path, content, code):
    src = tmp_path / "upload.obj"
    src.write_bytes(content)
    proc = meshtex("rebake", str(src), "--out", str(tmp_path / "o"))
    assert proc.returncode == 2
    assert f"error [{code}]" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_bad_parameter_names_itself(tmp_path):
    src = write_obj_bundle(torus(segments=8, rings=4, texture_size=16), tmp_path / "s")
    proc = meshtex("rebake", str(src), "--out", str(tmp_path / "o"), "--texture-size", "10")
    assert proc.returncode == 2 and "texture_size" in proc.stderr and "Traceback" not in proc.stderr
    proc = meshtex(
        "rebake", str(src), "--out", str(tmp_path / "o"), "--uv", "keep", "--camera-layout", "list"
    )
    assert proc.returncode == 2 and "angles" in proc.stderr
