"""Texturing parameters: quality presets and their precedence, bounds, the work per stage."""

from __future__ import annotations

import pytest

from engine.costs import stage_work
from engine.errors import ParamError
from engine.params import TextureParams
from engine.presets import PRESET_FIELDS, PRESETS


def test_standard_is_the_papers_defaults():
    p = TextureParams(prompt="x")
    assert p.quality == "standard"
    assert (p.steps, p.views, p.resolution, p.invert_steps, p.texture_size) == (50, 8, 512, 40, 1024)
    assert p.latent_texture_size == "auto" and p.view_chunk == "auto"


@pytest.mark.parametrize("quality", list(PRESETS))
def test_a_preset_sets_its_fields_together_and_explicit_values_win(quality):
    p = TextureParams(prompt="x", quality=quality)
    assert {name: getattr(p, name) for name in PRESET_FIELDS} == PRESETS[quality]
    p.check()
    mixed = TextureParams(prompt="x", quality=quality, steps=7, texture_size=2048)
    assert mixed.steps == 7 and mixed.texture_size == 2048
    assert mixed.views == PRESETS[quality]["views"] and mixed.resolution == PRESETS[quality]["resolution"]


def test_draft_is_lighter_than_standard_and_high_heavier():
    work = {q: sum(stage_work(TextureParams(prompt="x", quality=q)).values()) for q in PRESETS}
    assert work["draft"] < work["standard"] < work["high"]
    assert TextureParams(prompt="x", quality="high").views >= 16


def test_an_unknown_quality_names_itself():
    with pytest.raises(ParamError, match="quality"):
        TextureParams(prompt="x", quality="ultra")


def test_stage_work_follows_the_parameters():
    base = stage_work(TextureParams(prompt="x"))
    assert list(base) == ["load", "uv", "cameras", "rasterize", "diffuse", "invert", "fill", "bake", "export"]
    twice = stage_work(TextureParams(prompt="x", steps=100))
    assert twice["diffuse"] == pytest.approx(2 * base["diffuse"]) and twice["invert"] == base["invert"]
    off = stage_work(TextureParams(prompt="x", invert=False))
    assert off["invert"] < 0.1 * base["invert"]


def test_a_bad_value_is_a_param_error_naming_the_field_and_the_value():
    with pytest.raises(ParamError) as caught:
        TextureParams(prompt="x", steps=0, guidance_scale=float("nan"))
    err = caught.value
    assert err.code == "invalid_params" and isinstance(err, ValueError)
    assert {e["field"] for e in err.errors} == {"steps", "guidance_scale"}
    assert "steps" in err.message and "got 0" in err.message
    with pytest.raises(ParamError, match="needs angles"):
        TextureParams(prompt="x", camera_layout="list")
    with pytest.raises(ParamError, match="colour"):
        TextureParams(prompt="x", colour="red")
