"""The parameters of a job, declared once: pydantic models with their bounds, choices and
descriptions. No torch, so the service validates and publishes requests with them (its
``TextureJobParams`` and ``ImagesJobParams`` extend these), and the CLI derives its options from them."""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator
from pydantic_core import InitErrorDetails, PydanticCustomError

from engine.errors import ParamError
from engine.presets import PRESET_FIELDS, PRESETS, QUALITIES, preset_description
from engine.registry import AUTO, IMAGES, TEXTURE, check_backend, names

MODELS = names()  # the diffusion backends (engine.registry), as jobs and GET /v1/models name them
LAYOUTS = ("sphere", "hemisphere", "ring", "list")
UV_MODES = ("auto", "keep", "unwrap")
SCHEDULERS = ("ddim", "euler", "dpmsolver++", "unipc")
BACKGROUNDS = ("noise", "fixed")
FILL_MODES = ("joint", "sequential")
# the formats a job can write: model.glb, model.zip (OBJ + MTL + PNGs), texture.png, model.usdz
OUTPUT_FORMATS = ("glb", "zip", "png", "usdz")
DEFAULT_OUTPUTS = ("glb", "zip", "png")
OUTPUT_ARTIFACTS = {"glb": "model.glb", "zip": "model.zip", "png": "texture.png", "usdz": "model.usdz"}
# every artifact a job can write, with its media type (the API serves and lists only these)
ARTIFACTS: dict[str, str] = {
    "model.glb": "model/gltf-binary",
    "model.zip": "application/zip",
    "model.usdz": "model/vnd.usdz+zip",
    "texture.png": "image/png",
    "preview.png": "image/png",
    "views.png": "image/png",
    "references.png": "image/png",  # each concept-art reference beside the result from its view
    "reference_overlap.png": "image/png",  # a reference that does not fit the mesh: both drawn
    "grid.png": "image/png",
    "metrics.json": "application/json",
    "manifest.json": "application/json",
}
# what every texture job writes beside its formats, in this order
ALWAYS_WRITTEN = ("preview.png", "views.png", "metrics.json", "manifest.json")
# a job with variants also writes each look's texture as texture_<name>.png (engine.io.result.texture_name)
VARIANT_TEXTURE = r"texture_[A-Za-z0-9][A-Za-z0-9_-]{0,63}\.png"
ARTIFACT_NAME = "^(" + "|".join(re.escape(n) for n in ARTIFACTS) + "|" + VARIANT_TEXTURE + ")$"


def artifact_media_type(name: str) -> str | None:
    """The media type of an artifact name a job may write, or None for a name no job writes."""
    if name in ARTIFACTS:
        return ARTIFACTS[name]
    return "image/png" if re.fullmatch(VARIANT_TEXTURE, name) else None


# the stages of a texturing job in order, as its progress names them (texture_mesh reports the middle ones)
JOB_STAGES = ("load", "uv", "cameras", "rasterize", "diffuse", "invert", "fill", "bake", "export")

BOUNDS: dict[str, tuple[float, float]] = {  # name: (low, high), inclusive
    "seed": (0, 2**63 - 1),
    "steps": (1, 200),
    "guidance_scale": (0.0, 50.0),
    "eta": (0.0, 1.0),
    "views": (1, 32),
    "front_weight": (0.1, 10.0),
    "alpha": (0.0, 1.0),
    "weight_power": (0.0, 8.0),
    "resolution": (64, 1024),
    "texture_size": (512, 4096),
    "invert_steps": (0, 500),
    "invert_lr": (1e-5, 1.0),
    "invert_tol": (0.0, 1.0),
    "invert_texture_size": (64, 2048),
    "latent_texture_size": (16, 2048),
    "view_chunk": (1, 32),
    "fill_views": (0, 32),
    "fill_target": (0.5, 1.0),
    "fill_candidates": (8, 256),
    "variant_alpha": (0.0, 0.97),
    "reference_min_iou": (0.0, 1.0),
}
MAX_PROMPT = 1000
MAX_VARIANTS = 16  # the engine's bound; a server's MESHTEX_MAX_VARIANTS (default 8) may be lower
MAX_MATERIALS = 256
VARIANT_NAME = r"^[A-Za-z0-9][A-Za-z0-9_-]{0,63}$"  # a file name part, a USD variant name too
MAX_REFERENCES = 6
REFERENCE_WORK_SIDE = 2048  # a reference is kept at most this many pixels a side once read
# a reference's named views, as (azimuth, elevation) degrees in the frame of ``angles``: the front
# looks along +Z, ``right`` is the camera on +X
REFERENCE_VIEWS = {
    "front": (0.0, 0.0),
    "back": (180.0, 0.0),
    "right": (90.0, 0.0),
    "left": (-90.0, 0.0),
    "top": (0.0, 90.0),
    "bottom": (0.0, -90.0),
}

# A job's memory budget: the peak that the worker process's memory on its device may reach during a job,
# the resident model included (a worker setting, MESHTEX_MEMORY_BUDGET; "auto" = these). CUDA: standard
# at 8 or 16 views peaks under 12 GiB with it; the CPU: a 16-view job peaks within 1.3x of a 4-view one.
DEFAULT_MEMORY_BUDGET = {"cuda": 11 * 2**30, "cpu": 3 * 2**30}
_UNITS = {"": 1, "b": 1, "k": 1e3, "kb": 1e3, "m": 1e6, "mb": 1e6, "g": 1e9, "gb": 1e9, "t": 1e12, "tb": 1e12}
_UNITS.update({"kib": 2**10, "mib": 2**20, "gib": 2**30, "tib": 2**40})


def parse_memory(value: str | int | float, name: str = "memory_budget") -> int | None:
    """Bytes of a memory size: an int, or a string such as "12GiB", "11.5 GiB", "8G" (powers of 10 for
    G/GB, of 2 for GiB), "auto" (None: the device's default). Raises ``ValueError`` naming ``name``."""
    if isinstance(value, bool):
        raise ValueError(f"{name} must be bytes, a size such as '12GiB', or 'auto', got {value!r}")
    if isinstance(value, int | float):
        number, unit = float(value), ""
    else:
        text = str(value).strip().lower().replace(" ", "")
        if text == "auto":
            return None
        digits = text.rstrip("abcdefghijklmnopqrstuvwxyz")
        number_text, unit = digits, text[len(digits) :]
        try:
            number = float(number_text)
        except ValueError:
            number = float("nan")
        if unit not in _UNITS:
            number = float("nan")
    if not math.isfinite(number) or number <= 0:
        raise ValueError(f"{name} must be bytes, a size such as '12GiB', or 'auto', got {value!r}")
    size = int(number * _UNITS[unit])
    if size < 64 * 2**20:
        raise ValueError(f"{name} must be at least 64 MiB, got {value!r} ({size} bytes)")
    return size


def default_memory_budget(device_type: str) -> int:
    """The budget "auto" gives on a device type ("cuda" or "cpu")."""
    return DEFAULT_MEMORY_BUDGET["cuda" if device_type == "cuda" else "cpu"]


# the choices as types, from the tuples above (one spelling of each)
Quality = Literal[QUALITIES]  # type: ignore[valid-type]
Scheduler = Literal[SCHEDULERS]  # type: ignore[valid-type]
Layout = Literal[LAYOUTS]  # type: ignore[valid-type]
UvMode = Literal[UV_MODES]  # type: ignore[valid-type]
Background = Literal[BACKGROUNDS]  # type: ignore[valid-type]
FillMode = Literal[FILL_MODES]  # type: ignore[valid-type]
OutputFormat = Literal[OUTPUT_FORMATS]  # type: ignore[valid-type]
NOT_BLANK = r"\S"  # a prompt has a character other than white space
Prompt = Annotated[str, Field(min_length=1, max_length=MAX_PROMPT, pattern=NOT_BLANK)]
MaterialName = Annotated[str, Field(min_length=1, max_length=256)]
MaterialIndex = Annotated[int, Field(ge=0, strict=True)]  # strict: true is not material 1
NegativePrompt = Annotated[str, Field(max_length=MAX_PROMPT, description="what the result should not show")]


def _b(name: str, description: str = "", default: Any = ...) -> Any:
    lo, hi = BOUNDS[name]
    return Field(default, ge=lo, le=hi, description=description or None)


def plain_message(msg: str) -> str:
    """A validation message as a sentence: without pydantic's "Value error, " and the like."""
    for prefix in ("Value error, ", "Assertion failed, "):
        msg = msg.removeprefix(prefix)
    return msg


def param_errors(exc: ValidationError) -> list[dict[str, str]]:
    """Each problem of a validation as {"field", "message", "type"}."""
    return [
        {
            "field": ".".join(str(p) for p in e["loc"]) or "params",
            "message": plain_message(e["msg"]),
            "type": e["type"],
        }
        for e in exc.errors()
    ]


def as_validation_error(exc: ParamError, title: str) -> ValidationError:
    """A :class:`ParamError` as pydantic's ``ValidationError``, each problem at its field's location
    (raised from a model validator, it keeps those locations)."""
    details = [
        InitErrorDetails(
            type=PydanticCustomError(e.get("type") or exc.code, "{reason}", {"reason": e["message"]}),
            loc=tuple(int(p) if p.isdigit() else p for p in e["field"].split(".")),
            input=None,
        )
        for e in exc.errors or [{"field": "params", "message": exc.message}]
    ]
    return ValidationError.from_exception_data(title, details)


class Params(BaseModel):
    """Frozen, no unknown fields, no inf or NaN."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)

    def check(self) -> None:
        """Validate again (for an instance built without validation, e.g. ``model_construct``)."""
        type(self)(**self.model_dump())


class RaisesParamError:
    """Constructing one with a bad value raises :class:`ParamError` (``invalid_params``) naming each
    field and the value, for the engine's callers. (The API's job models, which extend the same fields,
    keep pydantic's ``ValidationError``, whose locations its problem+json lists.)"""

    def __init__(self, **data: Any) -> None:
        try:
            super().__init__(**data)
        except ValidationError as exc:
            errors = param_errors(exc)
            detail = "; ".join(
                f"{e['field']}: {e['message']}" + (f" (got {i['input']!r:.60})" if "input" in i else "")
                for e, i in zip(errors, exc.errors())
            )
            raise ParamError(f"invalid {type(self).__name__}: {detail}", errors=errors) from None


@dataclass(frozen=True)
class LookSpec:
    """One look to texture: name, prompt, negative prompt and seed (the job's where the variant has none)."""

    name: str
    prompt: str
    negative_prompt: str
    seed: int


class Variant(Params):
    """One look of a job with variants: its name (the glTF variant, the USD variant, the file names),
    prompt, and optionally its own negative prompt and seed (unset: the job's)."""

    name: str = Field(
        pattern=VARIANT_NAME,
        description="the look's name (letters, digits, '_' and '-', 1-64, starting with a letter or "
        "digit), distinct in the job regardless of case",
    )
    prompt: Prompt = Field(description="what this look's texture should show")
    negative_prompt: str | None = Field(
        default=None, max_length=MAX_PROMPT, description="unset: the job's negative prompt"
    )
    seed: int | None = Field(default=None, ge=0, le=2**63 - 1, description="unset: the job's seed")

    @model_validator(mode="before")
    @classmethod
    def _from_text(cls, data: Any) -> Any:
        """``"NAME=PROMPT"`` (the CLI's ``--variant``) is ``{"name": NAME, "prompt": PROMPT}``."""
        if isinstance(data, str):
            name, sep, prompt = data.partition("=")
            if not sep:
                raise ValueError(f"a variant is NAME=PROMPT, got {data[:80]!r}")
            return {"name": name.strip(), "prompt": prompt.strip()}
        return data


class Reference(Params):
    """One concept-art image tied to a view: ``view`` (front, back, left, right, top, bottom, or
    "az,el" in degrees), ``image`` (the file: the name of the upload's ``reference`` part, or a path for
    the CLI), and the look it belongs to (unset: every look)."""

    view: str = Field(max_length=40, description="front, back, left, right, top, bottom, or 'az,el' degrees")
    image: str = Field(min_length=1, max_length=255, description="the image: its upload part's file name")
    look: str | None = Field(default=None, pattern=VARIANT_NAME, description="the look it is for; unset: all")

    @model_validator(mode="before")
    @classmethod
    def _from_text(cls, data: Any) -> Any:
        """``"[LOOK:]VIEW=IMAGE"`` (the CLI's ``--reference``) is ``{"look", "view", "image"}``."""
        if isinstance(data, str):
            head, sep, image = data.partition("=")
            if not sep:
                raise ValueError(f"a reference is [LOOK:]VIEW=IMAGE, got {data[:80]!r}")
            look, colon, view = head.rpartition(":") if ":" in head else ("", "", head)
            return {"view": view.strip(), "image": image.strip(), **({"look": look.strip()} if colon else {})}
        return data

    @model_validator(mode="after")
    def _known_view(self) -> Reference:
        self.angles()
        return self

    def angles(self) -> tuple[float, float]:
        """(azimuth, elevation) degrees of the view."""
        name = self.view.strip().lower()
        if name in REFERENCE_VIEWS:
            return REFERENCE_VIEWS[name]
        try:
            az, el = (float(x) for x in name.split(","))
        except ValueError:
            raise ValueError(
                f"a reference's view is one of {', '.join(REFERENCE_VIEWS)} or 'az,el' degrees, "
                f"got {self.view!r}"
            ) from None
        if not (-360.0 <= az <= 360.0 and -90.0 <= el <= 90.0):
            raise ValueError(
                f"a reference's view 'az,el' has az in [-360, 360], el in [-90, 90], got {self.view!r}"
            )
        return az, el


class TextureFields(Params):
    """The texturing parameters a job may set, as the caller gives them (preset fields may be unset)."""

    model_config = ConfigDict(
        # what the validator below checks, stated in the schema
        json_schema_extra={
            "if": {"properties": {"camera_layout": {"const": "list"}}, "required": ["camera_layout"]},
            "then": {"properties": {"angles": {"type": "array", "minItems": 1}}, "required": ["angles"]},
            "anyOf": [
                {"required": ["prompt"], "properties": {"prompt": {"type": "string"}}},
                {"required": ["variants"], "properties": {"variants": {"type": "array"}}},
            ],
        },
    )

    prompt: Prompt | None = Field(
        default=None,
        description="what the texture should show (needed unless variants are given; beside variants "
        "it is the first look, named 'default')",
    )
    negative_prompt: NegativePrompt = ""
    variants: tuple[Variant, ...] | None = Field(
        default=None,
        min_length=1,
        max_length=MAX_VARIANTS,
        description="several looks in one job: the geometry work runs once, the glb holds them as "
        "KHR_materials_variants (the first is the default), the usdz as a variant set 'texture', the "
        "zip one MTL and the png one texture per look",
    )
    variant_alpha: float = _b(
        "variant_alpha",
        "how strongly the looks share their layout: at each denoising step every look's latent "
        "texture moves this share of the way to the looks' mean (Alg. 1's joint update; 0: "
        "independent looks, the same as separate jobs with their seeds; 0.03 is Alg. 1's alpha 0.97); "
        "a value over 0 also starts every look from the first look's noise",
        0.0,
    )
    references: tuple[Reference, ...] | None = Field(
        default=None,
        min_length=1,
        max_length=MAX_REFERENCES,
        description="concept art for named views: each image is aligned to the mesh's silhouette "
        "from its view, held in the denoising loop so that the other views agree with it, and baked "
        "where it sees the surface; the prompt paints the rest",
    )
    reference_min_iou: float = _b(
        "reference_min_iou",
        "the least overlap (IoU) of a reference's subject with the mesh's silhouette after alignment; "
        "below it the job fails reference_misaligned instead of painting the image onto the wrong place",
        0.85,
    )
    materials: tuple[MaterialName | MaterialIndex, ...] | None = Field(
        default=None,
        min_length=1,
        max_length=MAX_MATERIALS,
        json_schema_extra={"uniqueItems": True},
        description="texture only these materials (glTF material names or indices, OBJ usemtl "
        "names); the others come back as they went in and are shown to the model as known pixels",
    )
    quality: Quality | None = Field(
        default=None,
        description="preset for steps, views, resolution, invert_steps, texture_size, "
        "latent_texture_size and fill_views; unset: standard (a server: its default, draft where it "
        "runs the tiny model)",
    )
    seed: int = _b("seed", "the seed of every random draw: the same inputs and seed give the same texture", 0)
    steps: Annotated[int, _b("steps")] | None = Field(
        default=None, description=preset_description("steps", "denoising steps")
    )
    guidance_scale: float = _b("guidance_scale", "classifier-free guidance", 7.5)
    scheduler: Scheduler = Field(default="ddim", description="the diffusion scheduler")
    eta: float = _b("eta", "DDIM eta (its noise is drawn in texture space)", 0.0)
    views: Annotated[int, _b("views")] | None = Field(
        default=None, description=preset_description("views", "views around the mesh")
    )
    camera_layout: Layout = Field(default="sphere", description="where the cameras are")
    angles: tuple[tuple[float, Annotated[float, Field(ge=-90.0, le=90.0)]], ...] | None = Field(
        default=None,
        min_length=1,
        max_length=32,
        description="(azimuth, elevation) degrees of each view, for camera_layout list (and only there)",
    )
    front_weight: float = _b("front_weight", "weight of the front view in the texture update", 1.0)
    view_prompts: bool = Field(
        default=True, description="append ', front view', ', back view' etc. to the prompt"
    )
    sh_order: Literal[0, 1, 2] = Field(
        default=1, description="spherical-harmonic order of the latent texture"
    )
    alpha: float = _b("alpha", "how strongly the views are pulled to the latent texture at each step", 0.9)
    latent_texture_size: Literal["auto"] | Annotated[int, _b("latent_texture_size")] | None = Field(
        default=None,
        description=preset_description("latent_texture_size", "side of the latent texture, or auto"),
    )
    weight_power: float = _b("weight_power", "exponent of the view-angle weights", 1.0)
    resolution: Annotated[int, _b("resolution")] | None = Field(
        default=None, description=preset_description("resolution", "side of each view in pixels")
    )
    texture_size: Annotated[int, _b("texture_size")] | None = Field(
        default=None, description=preset_description("texture_size", "side of the baked texture in pixels")
    )
    uv: UvMode = Field(
        default="auto", description="keep the mesh's UVs, unwrap new ones, or auto (keep when usable)"
    )
    background: Background = Field(default="noise", description="the background behind the mesh")
    invert: bool = Field(default=True, description="GAN inversion of the views into the latent texture")
    invert_steps: Annotated[int, _b("invert_steps")] | None = Field(
        default=None, description=preset_description("invert_steps", "steps of the inversion")
    )
    invert_lr: float = _b("invert_lr", "learning rate of the inversion", 0.02)
    invert_tol: float = _b(
        "invert_tol", "the inversion stops when its loss improves by less than this", 0.001
    )
    invert_texture_size: int = _b("invert_texture_size", "side of the texture the inversion fits", 512)
    fill_views: Literal["auto"] | Annotated[int, _b("fill_views")] | None = Field(
        default=None,
        description=preset_description(
            "fill_views",
            "the most extra views that paint what the job's views missed but some exterior camera "
            "sees (0: none; auto: as many as the job has views), picked greedily after the main pass",
        ),
    )
    fill_target: float = _b(
        "fill_target",
        "fill views are added until this share of the exterior-visible texels is seen (or fill_views)",
        0.99,
    )
    fill_mode: FillMode = Field(
        default="joint",
        description="joint: one MultiDiffusion over all fill views; sequential: one fill view at a "
        "time, each seeing what the previous ones painted",
    )
    fill_invert: bool = Field(
        default=True,
        description="the fill views' latents pulled by the GAN inversion to agree with the main views "
        "(held fixed) and with each other where they paint (with invert)",
    )
    fill_candidates: int = _b(
        "fill_candidates", "candidate directions over the whole sphere for visibility and fill views", 64
    )
    view_chunk: Literal["auto"] | Annotated[int, _b("view_chunk")] = Field(
        default="auto",
        description="views per batched op (UNet, decode, inversion backward, spread): auto sizes it "
        "from the worker's memory budget and one view's cost, measured on the first chunk; it changes "
        "memory and speed, not the result",
    )
    outputs: tuple[OutputFormat, ...] = Field(
        default=DEFAULT_OUTPUTS,
        min_length=1,
        max_length=4,
        json_schema_extra={"uniqueItems": True},
        description="formats to write: glb (model.glb), zip (model.zip: OBJ + MTL + PNGs), png "
        "(texture.png), usdz (model.usdz); preview.png, views.png, metrics.json and manifest.json are "
        "always written, and the job lists only what was written",
    )

    def look_specs(self) -> list[LookSpec]:
        """The job's looks in order: the prompt (named 'default' when variants are given too), then
        each variant. One look without variants."""
        looks = []
        if self.prompt is not None:
            looks.append(LookSpec("default", self.prompt, self.negative_prompt, self.seed))
        for v in self.variants or ():
            neg = self.negative_prompt if v.negative_prompt is None else v.negative_prompt
            looks.append(LookSpec(v.name, v.prompt, neg, self.seed if v.seed is None else v.seed))
        return looks

    @model_validator(mode="after")
    def _consistent(self) -> TextureFields:
        if self.prompt is None and not self.variants:
            raise ValueError("a prompt or variants are needed")
        if self.variants:
            names = [v.name.casefold() for v in self.look_specs()]
            if len(set(names)) != len(names):  # a type of its own: a JSON schema cannot say it
                raise PydanticCustomError(
                    "duplicate_variant_names",
                    "variant names must be distinct regardless of case (a prompt beside them is "
                    "'default'), got {names}",
                    {"names": [v.name for v in self.look_specs()]},
                )
        if self.references:
            names = {k.name for k in self.look_specs()}
            seen = set()
            for ref in self.references:
                if ref.look is not None and ref.look not in names:
                    raise ValueError(
                        f"reference {ref.view!r} is for look {ref.look!r}, not one of {sorted(names)}"
                    )
                key = (ref.look, ref.angles())
                if key in seen:
                    raise ValueError(
                        f"two references for the view {ref.view!r}" + (f" of {ref.look}" if ref.look else "")
                    )
                seen.add(key)
        if self.materials is not None and len(set(self.materials)) != len(self.materials):
            raise ValueError(f"materials must not repeat, got {list(self.materials)}")
        if len(set(self.outputs)) != len(self.outputs):
            raise ValueError(f"outputs must not repeat a format, got {list(self.outputs)}")
        if self.camera_layout == "list" and not self.angles:
            raise ValueError("camera_layout 'list' needs angles: (azimuth, elevation) pairs")
        return self


class TextureParams(RaisesParamError, TextureFields):
    """Every parameter of a texturing run, presets filled.

    ``quality`` fills the preset fields (steps, views, resolution, invert_steps, texture_size,
    latent_texture_size, fill_views) left unset; explicit values win. ``view_chunk`` bounds how many views one
    batched op takes at once; it changes memory and speed, not the result.
    """

    quality: Quality = Field(
        default="standard", description=TextureFields.model_fields["quality"].description
    )
    uv_budget_s: float = Field(
        default=60.0,
        gt=0,
        description="seconds an unwrap may take (xatlas within it, else a projection atlas): a host "
        "setting (MESHTEX_UV_BUDGET_S on workers), not a job parameter",
    )

    @model_validator(mode="before")
    @classmethod
    def _fill_presets(cls, data: Any) -> Any:
        if isinstance(data, dict):
            quality = data.get("quality") or "standard"
            if quality in PRESETS:  # otherwise the field's own check names it
                data = {**data, "quality": quality}
                for name in PRESET_FIELDS:
                    if data.get(name) is None:
                        data[name] = PRESETS[quality][name]
        return data


class ImagesFields(Params):
    """Consistent 2D diffusion (Alg. 1): N prompts, a centred shared square (half the resolution when
    ``center_crop`` is unset) or a mask."""

    prompts: tuple[Prompt, ...] = Field(min_length=1, max_length=16, description="one prompt per image")
    negative_prompt: NegativePrompt = ""
    alpha: float = Field(default=0.97, ge=0.0, le=1.0, description="how strongly the shared region agrees")
    seed: int = _b("seed", "the seed of every random draw", 0)
    steps: int = Field(
        default=50, ge=BOUNDS["steps"][0], le=BOUNDS["steps"][1], description="denoising steps"
    )
    guidance_scale: float = _b("guidance_scale", "classifier-free guidance", 7.5)
    resolution: int = Field(
        default=512, ge=BOUNDS["resolution"][0], le=BOUNDS["resolution"][1], description="side of each image"
    )
    center_crop: Annotated[int, Field(ge=1, le=1024)] | None = Field(
        default=None,
        description="side of the centred shared square in pixels (a side over resolution shares the "
        "whole image); unset: half the resolution, or the mask",
    )


class ImagesParams(RaisesParamError, ImagesFields):
    """The parameters of a consistent-images run."""

    def crop(self) -> int:
        """The side of the shared centred square."""
        return min(self.center_crop or self.resolution // 2, self.resolution)


def texture_params(
    fields: TextureFields, model: str = AUTO, quality: str | None = None, **host: Any
) -> TextureParams:
    """The engine's parameters of a job's ``fields`` (the API's model, or the engine's own) for
    ``model``: the preset of their quality (unset: ``quality``, else standard) filled, every check of
    :class:`TextureParams`, then the backend's rules (:func:`engine.registry.check_backend`; ``auto``:
    those of every backend it may mean). ``host``: the worker's own settings (``uv_budget_s``).
    Raises :class:`ParamError` naming the field: what the worker refuses, the API refuses at submit."""
    data = fields.model_dump(include=set(TextureFields.model_fields))
    params = TextureParams(**{**data, "quality": fields.quality or quality}, **host)
    check_backend(model, scheduler=params.scheduler, resolution=params.resolution, capability=TEXTURE)
    return params


def images_params(fields: ImagesFields, model: str = AUTO) -> ImagesParams:
    """The engine's parameters of an images job's ``fields`` for ``model``, as :func:`texture_params`."""
    params = ImagesParams(**fields.model_dump(include=set(ImagesFields.model_fields)))
    check_backend(model, resolution=params.resolution, capability=IMAGES)
    return params
