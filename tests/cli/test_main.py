"""The meshtex command line, run as a user runs it (a subprocess of the installed console script)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from engine.io.samples import torus
from tests.conftest import texture_artifacts
from tests.engine.meshfiles import write_obj_bundle, zip_folder

ROOT = Path(__file__).resolve().parents[3]


def meshtex(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "cli.main", *args],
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
        (b"", "no_faces"),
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


@pytest.mark.slow  # about 7 s or more alone: the full tier
def test_bad_parameter_names_itself(tmp_path):
    src = write_obj_bundle(torus(segments=8, rings=4, texture_size=16), tmp_path / "s")
    proc = meshtex("rebake", str(src), "--out", str(tmp_path / "o"), "--texture-size", "10")
    assert proc.returncode == 2 and "texture_size" in proc.stderr and "Traceback" not in proc.stderr
    proc = meshtex(
        "rebake", str(src), "--out", str(tmp_path / "o"), "--uv", "keep", "--camera-layout", "list"
    )
    assert proc.returncode == 2 and "angles" in proc.stderr
    proc = meshtex("texture", str(src), "--prompt", "x", "--out", str(tmp_path / "o"), "--outputs", "glb,fbx")
    assert proc.returncode == 2 and "--outputs" in proc.stderr and "fbx" in proc.stderr


@pytest.mark.slow  # >= 10 s: the full tier
def test_texture_with_tiny_writes_every_artifact(tmp_path):
    src = write_obj_bundle(torus(segments=24, rings=12, texture_size=64), tmp_path / "src")
    out = tmp_path / "tex"
    proc = meshtex(
        "texture",
        str(src),
        "--prompt",
        "a glazed donut",
        "--out",
        str(out),
        "--model",
        "tiny",
        "--steps",
        "3",
        "--resolution",
        "128",
        "--texture-size",
        "512",
        "--views",
        "4",
        "--invert-steps",
        "2",
        "--invert-texture-size",
        "128",
        "--device",
        "cpu",
        "--quality",
        "draft",
        "--outputs",
        "glb,zip,png,usdz",
    )
    assert proc.returncode == 0, proc.stderr
    for name in texture_artifacts(("glb", "zip", "png", "usdz")):
        assert (out / name).is_file(), name
    assert "diffuse:" in proc.stderr and "3/3" in proc.stderr  # the tqdm progress bar
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["params"]["steps"] == 3 and manifest["model"]["backend"] == "tiny"
    # the preset fills what was not given; what was given wins
    assert manifest["params"]["quality"] == "draft" and manifest["params"]["latent_texture_size"] == 128


@pytest.mark.slow  # >= 10 s: the full tier
def test_texture_with_oracle_reference(tmp_path):
    src = write_obj_bundle(torus(segments=24, rings=12, texture_size=64), tmp_path / "src")
    proc = meshtex(
        "texture",
        str(src),
        "--prompt",
        "ignored",
        "--out",
        str(tmp_path / "o"),
        "--model",
        f"oracle:{src}",
        "--steps",
        "5",
        "--resolution",
        "128",
        "--texture-size",
        "512",
        "--device",
        "cpu",
    )
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout.strip().splitlines()[-1])["reprojection_psnr_db"] > 30


def test_missing_model_weights_are_a_clear_error(tmp_path):
    src = write_obj_bundle(torus(segments=8, rings=4, texture_size=16), tmp_path / "s")
    proc = meshtex(
        "texture",
        str(src),
        "--prompt",
        "x",
        "--out",
        str(tmp_path / "o"),
        "--model",
        "sd2-depth",
        "--model-path",
        str(tmp_path / "no-weights"),
        "--device",
        "cpu",
    )
    assert proc.returncode == 2
    assert "error [model_not_found]" in proc.stderr and str(tmp_path / "no-weights") in proc.stderr
    assert "Traceback" not in proc.stderr


@pytest.mark.slow  # about 7 s or more alone: the full tier
def test_images_with_a_center_crop(tmp_path):
    out = tmp_path / "imgs"
    proc = meshtex(
        "images",
        "--prompt",
        "a jungle",
        "--prompt",
        "gears",
        "--center-crop",
        "64",
        "--alpha",
        "0.97",
        "--out",
        str(out),
        "--model",
        "tiny",
        "--steps",
        "3",
        "--resolution",
        "128",
        "--device",
        "cpu",
    )
    assert proc.returncode == 0, proc.stderr
    assert (
        (out / "image_00.png").is_file() and (out / "image_01.png").is_file() and (out / "grid.png").is_file()
    )


def test_render_grid_and_turntable(tmp_path):
    from PIL import Image

    src = write_obj_bundle(torus(segments=16, rings=8, texture_size=32), tmp_path / "s")
    grid_png, strip_png = tmp_path / "grid.png", tmp_path / "strip.png"
    proc = meshtex(
        "render",
        str(src),
        "--out",
        str(grid_png),
        "--camera-layout",
        "list",
        "--angles",
        "0,0;90,0;180,0;0,80",
        "--resolution",
        "64",
    )
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout.strip().splitlines()[-1])["views"] == ["front", "right", "back", "top"]
    proc = meshtex("render", str(src), "--out", str(strip_png), "--turntable", "6", "--resolution", "64")
    assert proc.returncode == 0, proc.stderr
    grid, strip = Image.open(grid_png), Image.open(strip_png)
    assert grid.size == (2 * 64 + 3 * 4, 2 * 64 + 3 * 4)  # 2 x 2 tiles with 4 px padding
    assert strip.size == (6 * 64 + 7 * 4, 64 + 2 * 4)
    assert len(set(strip.convert("RGB").getdata())) > 50  # the mesh is drawn, textured


def test_a_bad_memory_budget_is_a_usage_error_naming_the_option():
    import argparse

    from cli.main import _memory_arg

    assert _memory_arg("11.5GiB") == "11.5GiB" and _memory_arg("auto") == "auto"
    with pytest.raises(argparse.ArgumentTypeError, match="--memory-budget"):
        _memory_arg("lots")


@pytest.mark.slow
def test_a_half_sent_request_head_and_a_stalled_body_are_closed(tmp_path):
    """A client that opens connections and sends half a request head, or a body that stops, holds
    nothing for long: the head deadline closes the first, the idle limit answers the second 408.
    While a body is in flight, the key's (and the address's) uploads in flight are capped."""
    import socket
    import time

    import httpx

    from service.testing.harness import service_env, start_api

    env = service_env(
        None,
        f"file://{tmp_path}/d",
        MESHTEX_HEADER_TIMEOUT_S="1",
        MESHTEX_BODY_IDLE_S="3",
        MESHTEX_MAX_UPLOADS_PER_KEY="1",
    )
    proc, base = start_api(env, tmp_path / "serve.log")
    try:
        host, port = base.removeprefix("http://").split(":")
        half = socket.create_connection((host, int(port)))
        half.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")  # and no blank line
        half.settimeout(5)
        start = time.monotonic()
        assert half.recv(100) == b""  # closed by the server
        assert time.monotonic() - start < 4
        body = socket.create_connection((host, int(port)))
        head = (
            "POST /v1/jobs HTTP/1.1\r\nHost: x\r\nContent-Type: multipart/form-data; boundary=b\r\n"
            "Content-Length: 100000\r\n\r\n--b\r\n"
        )
        body.sendall(head.encode())
        time.sleep(0.5)  # the server is reading that body now: the key's one upload in flight
        second = httpx.post(f"{base}/v1/jobs", files={"params": (None, "{}")}, timeout=10)
        assert second.status_code == 429 and second.json()["code"] == "too_many_uploads"
        body.settimeout(10)
        answer = b""
        while b"upload_stalled" not in answer and (part := body.recv(4096)):
            answer += part
        answer = answer.decode()
        assert answer.startswith("HTTP/1.1 408") and "upload_stalled" in answer
        # the stalled upload's slot is free again: the next one is read (and refused for its content)
        after = httpx.post(f"{base}/v1/jobs", files={"params": (None, "{}")}, timeout=10)
        assert after.status_code == 422
        half.close()
        body.close()
    finally:
        proc.stop()


def test_texture_takes_concept_art_for_named_views_and_refuses_art_of_another_object(tmp_path, glctx):
    from engine.io.glb import mesh_glb_bytes
    from engine.io.samples import concept_art as render
    from engine.io.samples import cup

    shape = cup(segments=24)
    (tmp_path / "cup.glb").write_bytes(mesh_glb_bytes(shape, shape.materials[0].image[..., :3]))
    (tmp_path / "front.png").write_bytes(render(glctx, shape, (0, 0)))
    (tmp_path / "donut.png").write_bytes(render(glctx, torus(segments=24, rings=12), (-90, 0)))
    job = ["texture", str(tmp_path / "cup.glb"), "--prompt", "a cup", "--model", "tiny", "--steps", "1"]
    job += [
        "--views",
        "2",
        "--resolution",
        "128",
        "--texture-size",
        "512",
        "--no-invert",
        "--fill-views",
        "0",
    ]
    proc = meshtex(*job, "--reference", f"front={tmp_path / 'front.png'}", "--out", str(tmp_path / "o"))
    assert proc.returncode == 0, proc.stderr
    [ref] = json.loads((tmp_path / "o" / "metrics.json").read_text())["references"]
    assert ref["view"] == "front" and ref["iou"] > 0.95
    manifest = json.loads((tmp_path / "o" / "manifest.json").read_text())
    assert "references.png" in manifest["artifacts"] and (tmp_path / "o" / "references.png").is_file()
    assert manifest["references"] == [ref]  # the fit in the manifest too
    wrong = meshtex(*job, "--reference", f"left={tmp_path / 'donut.png'}", "--out", str(tmp_path / "w"))
    assert wrong.returncode == 2 and "error [reference_misaligned]" in wrong.stderr
    assert (tmp_path / "w" / "reference_overlap.png").is_file()
    # a view that is not one is a usage error naming the views
    bad = meshtex(*job, "--reference", f"side={tmp_path / 'front.png'}", "--out", str(tmp_path / "b"))
    assert bad.returncode == 2 and "front, back" in bad.stderr
