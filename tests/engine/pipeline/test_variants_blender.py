"""Blender imports a variants GLB with its KHR_materials_variants; displaying a variant swaps the materials.

Blender is the ``bpy`` module from PyPI in its own virtual environment (``tools/bpy-venv``, made by
``scripts/bootstrap.sh --dev``: its wheel pins an older numpy than the project's); the import runs in a
subprocess, ``tests/tools/blender_variants.py``.
"""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import pytest

from tests.engine.conftest import fast

ROOT = Path(__file__).resolve().parents[3]
BPY_PYTHON = ROOT / "tools" / "bpy-venv" / "bin" / "python"
SCRIPT = ROOT / "tests" / "tools" / "blender_variants.py"
MARKER = "VARIANTS_JSON: "

TINY = fast(steps=2)
LOOKS = ["wood", "metal", "gold"]


def _bpy_python() -> Path:
    if not BPY_PYTHON.exists():
        if os.environ.get("CI"):
            pytest.fail(f"Blender's bpy is missing at {BPY_PYTHON}: scripts/bootstrap.sh --dev installs it")
        pytest.skip("Blender's bpy is not installed (scripts/bootstrap.sh --dev puts it in tools/bpy-venv)")
    return BPY_PYTHON


def blender_variants(glb: Path) -> dict:
    """What Blender's glTF importer makes of ``glb``: the report of tests/tools/blender_variants.py."""
    proc = subprocess.run(
        [str(_bpy_python()), str(SCRIPT), str(glb)],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=glb.parent,
    )
    assert proc.returncode == 0, proc.stderr[-4000:] or proc.stdout[-4000:]
    lines = [line for line in proc.stdout.splitlines() if line.startswith(MARKER)]
    assert len(lines) == 1, proc.stdout[-4000:]
    return json.loads(lines[0][len(MARKER) :])


@pytest.mark.slow
def test_blender_lists_the_variants_and_switching_one_swaps_the_material(glctx, tmp_path):
    _bpy_python()  # skip before the texturing when there is no Blender
    from engine.backends.tiny import load_tiny
    from engine.io.samples import torus
    from engine.params import TextureParams
    from engine.pipeline.context import JobContext
    from engine.pipeline.outputs import write_outputs
    from engine.pipeline.texture import texture_mesh

    params = TextureParams(
        variants=[{"name": name, "prompt": f"a {name} donut"} for name in LOOKS], outputs=("glb",), **TINY
    )
    mesh = torus(segments=32, rings=16, texture_size=128)
    result = texture_mesh(mesh, JobContext(load_tiny(seed=0), glctx, params))
    write_outputs(glctx, result, tmp_path, mesh_name="donut")

    report = blender_variants(tmp_path / "model.glb")

    assert report["variants"] == LOOKS, report["variants"]
    shown = report["displayed"]
    assert list(shown) == LOOKS
    objects = set(report["imported"])
    assert objects, report
    for name in LOOKS:
        assert set(shown[name]) == objects, (name, shown[name])
    for obj in objects:
        slots = {name: shown[name][obj] for name in LOOKS}
        assert all(slots[name] for name in LOOKS), slots
        for index in range(len(slots[LOOKS[0]])):
            looks = [slots[name][index] for name in LOOKS]
            materials = [look["material"] for look in looks]
            images = [look["base_color_image"] for look in looks]
            pixels = [look["image_sha256"] for look in looks]
            assert None not in materials and None not in images, looks
            assert len(set(materials)) == len(LOOKS), f"{obj} slot {index}: materials {materials}"
            assert len(set(images)) == len(LOOKS), f"{obj} slot {index}: base colour images {images}"
            assert len(set(pixels)) == len(LOOKS), f"{obj} slot {index}: the images' pixels are the same"
        # as imported, the object shows the first variant's (the default) material
        assert report["imported"][obj] == slots[LOOKS[0]]
