"""Pydantic schema families per resource: job creation parameters, the public job, lists, models."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from engine.params import BOUNDS, DEFAULT_OUTPUTS, MAX_PROMPT, PRESETS

STATUSES = ("queued", "running", "succeeded", "failed", "canceled")
Status = Literal["queued", "running", "succeeded", "failed", "canceled"]
EVENTS = ("status", "stage", "progress", "log", "terminal")
ARTIFACTS = {
    "model.glb": "model/gltf-binary",
    "model.zip": "application/zip",
    "model.usdz": "model/vnd.usdz+zip",
    "texture.png": "image/png",
    "preview.png": "image/png",
    "views.png": "image/png",
    "grid.png": "image/png",
    "metrics.json": "application/json",
    "manifest.json": "application/json",
}


NOT_BLANK = r"\S"  # a prompt has a character other than white space


def _b(name: str, **kw):
    lo, hi = BOUNDS[name]
    return Field(ge=lo, le=hi, **kw)


def _preset(name: str) -> str:
    values = ", ".join(f"{q} {p[name]}" for q, p in PRESETS.items())
    return f"unset: from the quality preset ({values}); a value given here wins"


class TextureJobParams(BaseModel):
    """The engine's texturing parameters (bounds as the engine enforces them)."""

    model_config = ConfigDict(
        extra="forbid",
        allow_inf_nan=False,
        # what the validator below checks, stated in the schema
        json_schema_extra={
            "if": {"properties": {"camera_layout": {"const": "list"}}, "required": ["camera_layout"]},
            "then": {"properties": {"angles": {"type": "array", "minItems": 1}}, "required": ["angles"]},
        },
    )

    prompt: Annotated[str, Field(min_length=1, max_length=MAX_PROMPT, pattern=NOT_BLANK)]
    negative_prompt: Annotated[str, Field(max_length=MAX_PROMPT)] = ""
    model: Literal["auto", "sd2-depth", "tiny", "oracle"] = "auto"
    quality: Literal["draft", "standard", "high"] | None = Field(
        default=None,
        description="preset for steps, views, resolution, invert_steps, texture_size and "
        "latent_texture_size; unset: the server's default (standard; draft where it runs the tiny model)",
    )
    seed: Annotated[int, _b("seed")] = 0
    steps: Annotated[int, _b("steps")] | None = Field(default=None, description=_preset("steps"))
    guidance_scale: Annotated[float, _b("guidance_scale")] = 7.5
    scheduler: Literal["ddim", "euler", "dpmsolver++", "unipc"] = "ddim"
    eta: Annotated[float, _b("eta")] = 0.0
    views: Annotated[int, _b("views")] | None = Field(default=None, description=_preset("views"))
    camera_layout: Literal["sphere", "hemisphere", "ring", "list"] = "sphere"
    angles: list[tuple[float, Annotated[float, Field(ge=-90.0, le=90.0)]]] | None = Field(
        default=None,
        min_length=1,
        max_length=32,
        description="(azimuth, elevation) degrees of each view, for camera_layout list (and only there)",
    )
    front_weight: Annotated[float, _b("front_weight")] = 1.0
    view_prompts: bool = True
    sh_order: Literal[0, 1, 2] = 1
    alpha: Annotated[float, _b("alpha")] = 0.9
    latent_texture_size: Literal["auto"] | Annotated[int, _b("latent_texture_size")] | None = Field(
        default=None, description=_preset("latent_texture_size")
    )
    weight_power: Annotated[float, _b("weight_power")] = 1.0
    resolution: Annotated[int, _b("resolution")] | None = Field(
        default=None, description=_preset("resolution")
    )
    texture_size: Annotated[int, _b("texture_size")] | None = Field(
        default=None, description=_preset("texture_size")
    )
    uv: Literal["auto", "keep", "unwrap"] = "auto"
    background: Literal["noise", "fixed"] = "noise"
    invert: bool = True
    invert_steps: Annotated[int, _b("invert_steps")] | None = Field(
        default=None, description=_preset("invert_steps")
    )
    invert_lr: Annotated[float, _b("invert_lr")] = 0.02
    invert_texture_size: Annotated[int, _b("invert_texture_size")] = 512
    view_chunk: Literal["auto"] | Annotated[int, _b("view_chunk")] = Field(
        default="auto",
        description="views per batched GPU op (UNet, decode, inversion backward): auto sizes it from "
        "free device memory; it changes memory and speed, not the result",
    )
    outputs: list[Literal["glb", "zip", "png", "usdz"]] = Field(
        default=list(DEFAULT_OUTPUTS),
        min_length=1,
        max_length=4,
        json_schema_extra={"uniqueItems": True},
        description="formats to write: glb (model.glb), zip (model.zip: OBJ + MTL + PNGs), png "
        "(texture.png), usdz (model.usdz); preview.png, views.png, metrics.json and manifest.json are "
        "always written, and the job lists only what was written",
    )

    @model_validator(mode="after")
    def _consistent(self) -> TextureJobParams:
        if len(set(self.outputs)) != len(self.outputs):
            raise ValueError(f"outputs must not repeat a format, got {self.outputs}")
        if self.camera_layout == "list" and not self.angles:
            raise ValueError("camera_layout 'list' needs angles: (azimuth, elevation) pairs")
        return self


class ImagesJobParams(BaseModel):
    """Consistent 2D diffusion (Alg. 1): N prompts, a centred shared square (half the resolution when
    ``center_crop`` is unset) or an uploaded mask."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    prompts: list[Annotated[str, Field(min_length=1, max_length=MAX_PROMPT, pattern=NOT_BLANK)]] = Field(
        min_length=1, max_length=16
    )
    negative_prompt: Annotated[str, Field(max_length=MAX_PROMPT)] = ""
    model: Literal["auto", "sd2-depth", "tiny"] = "auto"
    alpha: Annotated[float, Field(ge=0.0, le=1.0)] = 0.97
    seed: Annotated[int, _b("seed")] = 0
    steps: Annotated[int, _b("steps")] = 50
    guidance_scale: Annotated[float, _b("guidance_scale")] = 7.5
    resolution: Annotated[int, _b("resolution")] = 512
    center_crop: Annotated[int, Field(ge=1, le=1024)] | None = Field(
        default=None,
        description="side of the centred shared square in pixels (a side over resolution shares the "
        "whole image); unset: half the resolution, or the uploaded mask",
    )


class Progress(BaseModel):
    stage: str | None = None
    step: int = 0
    total: int = 0
    fraction: float = 0.0
    eta_s: float | None = None


class JobErrorInfo(BaseModel):
    code: str
    message: str


JobKind = Literal["texture", "images"]
UUID_FORMAT = {"format": "uuid"}
PARAMS_SCHEMA = {
    "description": "the job's parameters as accepted: TextureJobParams (kind texture) or ImagesJobParams",
    "anyOf": [
        {"$ref": "#/components/schemas/TextureJobParams"},
        {"$ref": "#/components/schemas/ImagesJobParams"},
    ],
}


class JobPublic(BaseModel):
    id: str = Field(json_schema_extra=UUID_FORMAT)
    kind: JobKind
    status: Status
    queue_position: int | None = None
    progress: Progress = Progress()
    created_at: datetime
    started_at: datetime | None = None
    finished_at: datetime | None = None
    params: dict = Field(json_schema_extra=PARAMS_SCHEMA)
    input_name: str | None = None
    error: JobErrorInfo | None = None
    artifacts: dict[str, str] = {}
    metrics: dict | None = None
    attempts: int = 0
    webhook_url: str | None = None
    links: dict[str, str] = {}


class JobList(BaseModel):
    items: list[JobPublic]
    next_cursor: str | None = None


class ModelInfo(BaseModel):
    name: str
    available: bool
    detail: str = ""


class ModelList(BaseModel):
    items: list[ModelInfo]


class Problem(BaseModel):
    """RFC 9457 problem details; ``code`` is stable and names the problem."""

    type: str
    title: str
    status: int
    detail: str
    code: str
    instance: str | None = None
    errors: list[dict] | None = None


class Health(BaseModel):
    status: str
    checks: dict[str, str] = {}
