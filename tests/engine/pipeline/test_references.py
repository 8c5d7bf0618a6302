"""Concept art for named views (``references``), measured with the oracle: the job's oracle paints one
texture (B), the references are renders of another (A), so what came from the references is told
apart from what the prompt's views painted."""

from __future__ import annotations

import io
from dataclasses import replace

import pytest
import torch
from PIL import Image

from engine.backends.oracle import OracleBackend
from engine.errors import ParamError
from engine.geometry.bake import fit_texture
from engine.geometry.project import backproject, view_weights
from engine.geometry.raster import rasterize
from engine.geometry.render import material_colors
from engine.io.samples import concept_art, cup, procedural_texture, torus
from engine.meshdata import Material
from engine.params import TextureParams
from engine.pipeline.context import JobContext
from engine.pipeline.references import KEEP_WEIGHT, ReferenceError, ReferenceMisaligned, read_references
from engine.pipeline.texture import texture_mesh

JOB = {"steps": 8, "views": 4, "resolution": 128, "texture_size": 512, "invert": False, "fill_views": 0}
JOB["uv"] = "keep"
REFS = ["front=front.png", "left=left.png"]


def textured(mesh, seed: int):
    return replace(mesh, materials=(Material("paint", image=procedural_texture(256, seed=seed)),))


def render(glctx, mesh, angles, size: int = 256, scale: float = 1.0, shift=(0.0, 0.0)) -> bytes:
    return concept_art(glctx, mesh, angles, size, scale, shift)


@pytest.fixture(scope="module")
def shapes():
    base = cup(segments=32)
    return base, textured(base, 0), textured(base, 7)  # the mesh, the art's texture A, the oracle's B


def job(glctx, shapes, images: dict | None, **extra):
    base, _, b = shapes
    params = TextureParams(prompt="a cup", **{**JOB, **extra}, **({"references": REFS} if images else {}))
    refs = read_references(params.references, images, 2**26) if images else []
    return texture_mesh(base, JobContext(OracleBackend(b), glctx, params), references=refs)


def truth(mesh, size: int) -> torch.Tensor:
    image = torch.from_numpy(mesh.materials[0].image[..., :3].copy()).permute(2, 0, 1).float() / 255.0
    return torch.nn.functional.interpolate(
        image[None], size=(size, size), mode="bilinear", align_corners=False
    )[0]


def seen_and_ceiling(glctx, art, result):
    """The texels the references' views see at a good angle, and the plain bake of renders of the art
    from those views alone (the most a bake of them can agree with it)."""
    cams = [c for c in result.cameras if c.label.startswith("reference")]
    mesh = result.mesh
    g = rasterize(
        glctx, mesh.normalized_vertices(), mesh.faces, cams, 128, uv=mesh.uv, face_mask=mesh.valid_faces()
    )
    w = view_weights(g.normal, g.mask, g.view_dirs)
    seen = backproject(torch.zeros(len(cams), 1, 128, 128), g.uv, w, 512, "nearest").weight >= KEEP_WEIGHT
    return seen, fit_texture(material_colors(art, g), g.uv, w, 512).texture


@pytest.fixture(scope="module")
def plain(glctx, shapes):
    return job(glctx, shapes, None)


@pytest.fixture(scope="module")
def art(glctx, shapes):
    _, a, _ = shapes
    return {"front.png": render(glctx, a, (0, 0)), "left.png": render(glctx, a, (-90, 0))}


@pytest.fixture(scope="module")
def with_art(glctx, shapes, art):
    return job(glctx, shapes, art)


def test_references_come_back_where_they_showed_the_surface_and_the_prompt_paints_the_rest(
    glctx, shapes, plain, with_art
):
    _, a, _ = shapes
    seen, ceiling = seen_and_ceiling(glctx, a, with_art)
    reference = truth(a, 512)
    error = (with_art.texture - reference).abs().mean(0)
    best = float((ceiling - reference).abs().mean(0)[seen].mean())
    assert int(seen.sum()) > 5000
    assert float(error[seen].mean()) <= best + 0.01  # as well as a bake of those views alone, within 0.01
    # over the whole texture the art's texture is nearer than without references
    before = float((plain.texture - reference).abs().mean())
    assert float(error.mean()) < before - 0.03
    figures = with_art.metrics["references"]
    assert [r["view"] for r in figures] == ["front", "left"] and all(r["iou"] > 0.95 for r in figures)
    assert [c.label for c in with_art.cameras][-2:] == ["reference front", "reference left"]


def test_the_fill_paints_around_the_art_and_leaves_it(glctx, shapes, art):
    _, a, _ = shapes
    result = job(glctx, shapes, art, fill_views="auto")
    assert result.fill_cameras  # the cup's inside and rim: what the four views and the art miss
    seen, ceiling = seen_and_ceiling(glctx, a, result)
    reference = truth(a, 512)
    best = float((ceiling - reference).abs().mean(0)[seen].mean())
    assert float((result.texture - reference).abs().mean(0)[seen].mean()) <= best + 0.01


def test_alignment_recovers_a_reference_drawn_smaller_and_off_centre(glctx, shapes, with_art):
    _, a, _ = shapes
    moved = {
        "front.png": render(glctx, a, (0, 0), scale=0.85, shift=(0.05, 0.05)),
        "left.png": render(glctx, a, (-90, 0), scale=0.85, shift=(0.05, -0.05)),
    }
    result = job(glctx, shapes, moved)
    for got, want in zip(result.metrics["references"], with_art.metrics["references"], strict=True):
        assert abs(got["iou"] - want["iou"]) <= 0.02
        assert abs(got["scale"] - want["scale"] / 0.85) < 0.03  # drawn smaller: scaled up to fit
    seen, _ = seen_and_ceiling(glctx, a, result)
    reference = truth(a, 512)
    moved_error = float((result.texture - reference).abs().mean(0)[seen].mean())
    centred_error = float((with_art.texture - reference).abs().mean(0)[seen].mean())
    assert abs(moved_error - centred_error) <= 0.01


def test_a_reference_of_another_object_is_refused_with_the_overlap_drawn(glctx, shapes):
    other = textured(torus(segments=32, rings=16), 0)
    wrong = {"front.png": render(glctx, other, (0, 0)), "left.png": render(glctx, other, (-90, 0))}
    with pytest.raises(ReferenceMisaligned, match="reference_min_iou") as info:
        job(glctx, shapes, wrong)
    assert info.value.code == "reference_misaligned" and info.value.overlap.shape == (128, 128, 3)


def _png(size: tuple[int, int], colour=(200, 40, 40), alpha: bool = False) -> bytes:
    im = Image.new("RGBA" if alpha else "RGB", size, colour + ((0,) if alpha else ()))
    buf = io.BytesIO()
    im.save(buf, "PNG")
    return buf.getvalue()


@pytest.mark.parametrize(
    ("data", "code"),
    [
        (b"not an image at all", "reference_unreadable"),
        (_png((4097, 16)), "image_too_large"),
        (_png((64, 64)), "reference_empty"),  # one plain colour: no subject on its background
        (_png((64, 64), alpha=True), "reference_empty"),  # all transparent
    ],
)
def test_a_bad_reference_image_is_refused_with_its_code(data, code):
    params = TextureParams(prompt="x", references=["front=a.png"])
    with pytest.raises(ReferenceError) as info:
        from engine.pipeline.references import subject_mask

        [ref] = read_references(params.references, {"a.png": data}, 2**26)
        subject_mask(ref.rgba)
    assert info.value.code == code


def test_a_large_reference_is_kept_reduced_with_its_aspect_and_subject():
    from engine.io.reference_image import read_reference_bytes, subject_mask

    im = Image.new("RGB", (3000, 1500), (250, 250, 250))  # a plain background, the subject in its middle
    im.paste((30, 90, 200), (1000, 500, 2000, 1000))
    buf = io.BytesIO()
    im.save(buf, "PNG")
    rgba = read_reference_bytes(buf.getvalue(), 2**26)
    assert rgba.shape == (1024, 2048, 4)
    assert abs(float(subject_mask(rgba).mean()) - 1 / 9) < 0.005  # the same share of the image


def test_bad_reference_parameters_name_what_is_wrong():
    with pytest.raises(ReferenceError, match="not sent") as info:
        read_references(TextureParams(prompt="x", references=["front=a.png"]).references, {}, 2**26)
    assert info.value.code == "reference_missing"
    for refs, words in (
        (["side=a.png"], "front, back"),
        (["front=a.png", "0,0=b.png"], "two references for the view"),
        ([f"{a},0=a{a}.png" for a in range(0, 70, 10)], "at most 6"),
        (["red:front=a.png"], "for look 'red'"),
    ):
        with pytest.raises(ParamError, match=words):
            TextureParams(prompt="x", references=refs)


def test_a_reference_given_to_one_look_paints_that_look_only(glctx, shapes, art):
    base, a, b = shapes
    looks = [{"name": "red", "prompt": "a red cup"}, {"name": "blue", "prompt": "a blue cup"}]
    params = TextureParams(variants=looks, **JOB, references=["red:front=front.png"])
    refs = read_references(params.references, art, 2**26)
    result = texture_mesh(base, JobContext(OracleBackend(b), glctx, params), references=refs)
    seen, _ = seen_and_ceiling(glctx, a, result)
    reference = truth(a, 512)
    red, blue = (look.texture() for look in result.looks)
    assert float((red - reference).abs().mean(0)[seen].mean()) < 0.02
    assert float((blue - reference).abs().mean(0)[seen].mean()) > 0.1  # the oracle's own texture there
    assert result.metrics["references"][0]["look"] == "red"


@pytest.mark.slow  # about 17 s: the scene's unwrap and bake
def test_a_scenes_chosen_material_takes_the_art_in_its_own_uvs_and_the_others_keep_theirs(glctx, tmp_path):
    """A glTF scene (a body, a wheel instanced three times, one material each) with ``materials`` set
    to the body's: its texture, in its own UVs, agrees with the art where the references see it as well
    as a bake of those views alone; the wheels keep their own texture and hold no art."""
    from engine.io.mesh import load_mesh
    from tests.engine.scenes import write_scene_glb

    scene = load_mesh(write_scene_glb(tmp_path / "scene.glb"))

    def painted(seed: int):
        looks = tuple(
            replace(m, base_color=(1.0, 1.0, 1.0, 1.0), image=procedural_texture(256, seed=seed + k))
            for k, m in enumerate(scene.materials)
        )
        return replace(scene, materials=looks)

    a, b = painted(0), painted(7)  # the art's textures, the input's (which the oracle paints)
    images = {"front.png": render(glctx, a, (0, 0)), "left.png": render(glctx, a, (-90, 0))}
    params = TextureParams(prompt="a toy truck", **JOB, references=REFS, materials=["paint"])
    refs = read_references(params.references, images, 2**26)
    result = texture_mesh(b, JobContext(OracleBackend(b), glctx, params), references=refs)
    assert set(result.looks[0].slots()) == {0}  # the rubber keeps its own texture

    cams = [c for c in result.cameras if c.label.startswith("reference")]
    g = rasterize(glctx, a.normalized_vertices(), a.faces, cams, 128, uv=a.uv, face_mask=a.valid_faces())
    body = torch.from_numpy(a.scene.material_faces(0))
    w = view_weights(g.normal, g.mask, g.view_dirs) * (body[g.face_id.clamp_min(0)] & (g.face_id >= 0))
    seen = backproject(torch.zeros(len(cams), 1, 128, 128), g.uv, w, 512, "nearest").weight >= KEEP_WEIGHT
    ceiling = fit_texture(material_colors(a, g), g.uv, w, 512).texture
    reference = truth(a, 512)
    error = (result.looks[0].texture(0).float() / 255.0 - reference).abs().mean(0)
    best = float((ceiling - reference).abs().mean(0)[seen].mean())
    assert int(seen.sum()) > 1500
    assert float(error[seen].mean()) <= best + 0.01  # 0.006 against 0.0015; 0.047 without the overlay
    assert all(r["iou"] > 0.95 for r in result.metrics["references"])
