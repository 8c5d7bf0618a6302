"""The CLI's options are derived from the parameter models: one option per field, the same bounds and
choices as the engine and the API."""

from __future__ import annotations

import pytest

from cli.main import build_parser
from cli.params import pairs, param_values
from engine.params import ImagesFields, ImagesParams, TextureFields, TextureParams
from service.domain.schemas import ImagesJobParams, TextureJobParams


def test_the_api_schema_and_the_cli_options_are_derived_from_the_one_declaration():
    for api, engine in ((TextureJobParams, TextureFields), (ImagesJobParams, ImagesFields)):
        published = api.model_json_schema()["properties"]
        declared = engine.model_json_schema()["properties"]
        assert set(published) - set(declared) == {"model"}  # the API adds the backend, nothing else
        assert all(published[name] == declared[name] for name in declared)
    parser = build_parser()
    subs = next(a for a in parser._actions if a.dest == "command").choices
    commands = (("texture", TextureParams), ("images", ImagesParams), ("submit", TextureJobParams))
    for command, model in commands:
        dests = {a.dest for a in subs[command]._actions}
        assert set(model.model_fields) <= dests, set(model.model_fields) - dests
    args = parser.parse_args(["texture", "m.obj", "--out", "o", "--prompt", "x", "--quality", "draft"])
    assert TextureParams(**param_values(args, TextureParams)) == TextureParams(prompt="x", quality="draft")


@pytest.mark.parametrize(
    ("argv", "expected"),
    [
        (["--angles", "0,0;90,30", "--camera-layout", "list"], {"angles": ((0.0, 0.0), (90.0, 30.0))}),
        (
            ["--view-chunk", "4", "--latent-texture-size", "auto"],
            {"view_chunk": 4, "latent_texture_size": "auto"},
        ),
        (["--no-view-prompts", "--invert"], {"view_prompts": False, "invert": True}),
        (["--sh-order", "2", "--outputs", "usdz"], {"sh_order": 2, "outputs": ("usdz",)}),
    ],
)
def test_each_kind_of_field_parses_to_what_the_model_takes(argv, expected):
    args = build_parser().parse_args(["texture", "m.obj", "--out", "o", "--prompt", "x", *argv])
    values = param_values(args, TextureParams)
    assert {k: v for k, v in values.items() if k != "prompt"} == {
        **expected,
        **({"camera_layout": "list"} if "angles" in expected else {}),
    }
    params = TextureParams(**values)
    assert all(getattr(params, k) == v for k, v in expected.items())


@pytest.mark.parametrize("argv", [["--sh-order", "3"], ["--outputs", "glb,obj"], ["--steps", "many"]])
def test_a_value_outside_the_declaration_is_refused_by_the_parser(argv):
    with pytest.raises(SystemExit):
        build_parser().parse_args(["texture", "m.obj", "--out", "o", "--prompt", "x", *argv])
    with pytest.raises(Exception, match="azimuth"):
        pairs("0,0;90")


def test_variants_and_materials_options_parse_to_the_jobs_looks_and_parts():
    argv = ["--variant", "wood=a wooden crate", "--variant", "metal=brushed steel", "--materials", "body,2"]
    for command in ("texture", "submit"):
        extra = ["--out", "o"] if command == "texture" else []
        args = build_parser().parse_args([command, "m.obj", *extra, *argv])
        model = TextureParams if command == "texture" else TextureJobParams
        params = model(**param_values(args, model))
        assert [(v.name, v.prompt) for v in params.look_specs()] == [
            ("wood", "a wooden crate"),
            ("metal", "brushed steel"),
        ]
        assert params.materials == ("body", 2) and params.prompt is None
    with pytest.raises(Exception, match="NAME=PROMPT"):
        TextureParams(
            **param_values(
                build_parser().parse_args(["texture", "m", "--out", "o", "--variant", "x"]), TextureParams
            )
        )
