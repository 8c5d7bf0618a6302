"""The Blender add-on in real Blender (the ``bpy`` module in ``tools/bpy-venv``) against an embedded
``meshtex serve`` on ``tiny``: its zip installs in a factory-settings session; Texture selected gives the
chosen material of a two-material object the job's texture and leaves the object, its transform, its
modifier and its other material as they were; the variants are listed; Cancel cancels a job the server
holds; a server's refusal is shown with its code. The driver is ``tests/tools/blender_addon.py``."""

from __future__ import annotations

import json
import os
import subprocess

import pytest

from service.domain.settings import hash_key
from service.testing.harness import ROOT, service_env, start_api

pytestmark = pytest.mark.slow
BPY_PYTHON = ROOT / "tools" / "bpy-venv" / "bin" / "python"
DRIVER = ROOT / "tests" / "tools" / "blender_addon.py"
MARKER = "ADDON_JSON: "
KEY = "blender-artist-key"


def build(out):
    """``clients/blender/build.py``'s build, loaded from its file (it is a script, not a package)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "meshtex_blender_build", ROOT / "clients" / "blender" / "build.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.build(out)


JOB = {"steps": 2, "views": 2, "resolution": 128, "texture_size": 512, "invert": False, "fill_views": 0}


def test_the_zip_holds_the_extension_and_is_the_same_bytes_each_build(tmp_path):
    import zipfile

    first = build(tmp_path / "a").read_bytes()
    second = build(tmp_path / "b")
    assert first == second.read_bytes()
    names = zipfile.ZipFile(second).namelist()
    assert "blender_manifest.toml" in names and "__init__.py" in names and "client.py" in names
    manifest = zipfile.ZipFile(second).read("blender_manifest.toml").decode()
    assert 'blender_version_min = "4.2.0"' in manifest and 'type = "add-on"' in manifest


def test_texture_selected_cancel_and_a_refusal_in_blender(tmp_path):
    if not BPY_PYTHON.exists():
        if os.environ.get("CI"):
            pytest.fail(f"Blender's bpy is missing at {BPY_PYTHON}: scripts/bootstrap.sh --dev installs it")
        pytest.skip("Blender's bpy is not installed (scripts/bootstrap.sh --dev puts it in tools/bpy-venv)")
    addon = build(tmp_path / "dist")
    hold = tmp_path / "hold"
    env = service_env(
        None,
        f"file://{tmp_path / 'data'}",
        MESHTEX_API_KEYS=f"artist={hash_key(KEY)}",
        MESHTEX_HOLD_FILE=str(hold),
    )
    api, base = start_api(env, tmp_path / "api.log", ready_path="/readyz")
    try:
        blender_env = {**os.environ, "BLENDER_USER_RESOURCES": str(tmp_path / "blender")}  # not the user's
        proc = subprocess.run(
            [str(BPY_PYTHON), str(DRIVER), str(addon), base, KEY, str(hold), json.dumps(JOB)],
            capture_output=True, text=True, timeout=300, cwd=tmp_path, env=blender_env,
        )  # fmt: skip
    finally:
        api.stop()
    assert proc.returncode == 0, proc.stderr[-4000:] or proc.stdout[-4000:]
    [line] = [x for x in proc.stdout.splitlines() if x.startswith(MARKER)]
    report = json.loads(line[len(MARKER) :])
    before, after = report["before"], report["textured"]

    # the object as it was, but for the chosen material
    assert after["status"] == "succeeded" and after["objects"] == ["Donut"]
    assert (
        after["name"] == "Donut" and after["matrix"] == before["matrix"] and after["modifiers"] == ["Bevel"]
    )
    paint, rubber = after["slots"]
    assert paint["material"].startswith("Paint (meshtex") and paint["images"] and all(report["images_packed"])
    assert rubber == before["slots"][1]  # the same datablock, untouched
    # the variants, and the glTF add-on's Display Variant swaps the paint
    assert report["variants"] == ["default", "blue"]
    assert report["displayed_blue"] == ["Paint (blue)", "Rubber"]
    # cancel: the server held the job in its diffusion, and the object is as the first job left it
    assert report["held"] == "diffuse"
    assert report["canceled"]["status"] == "canceled" and report["canceled"]["slots"] == after["slots"]
    # a refusal: the server's code and message on the panel, not a traceback
    refused = report["refused"]
    assert refused["status"] == "failed" and refused["error_code"] == "invalid_params"
    assert "steps" in refused["error_message"] and "Traceback" not in proc.stderr
    # or the result as a new collection, the object left alone
    beside = report["collection"]
    assert beside["status"] == "succeeded" and beside["slots"] == after["slots"]
    [(name, objects)] = [(n, o) for n, o in report["collections"].items() if n.startswith("meshtex ")]
    assert name == f"meshtex {beside['job_id'][:8]}" and objects == ["Donut.001"]
