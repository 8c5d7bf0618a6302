"""Pydantic schema families per resource: job creation parameters, the public job, lists, models."""

from __future__ import annotations

from datetime import datetime
from typing import Literal

from pydantic import BaseModel, Field, model_validator

from engine.errors import ParamError
from engine.params import ARTIFACT_NAME as ARTIFACT_NAME  # re-exported: the API serves these names
from engine.params import ARTIFACTS as ARTIFACTS
from engine.params import (
    MODELS,
    QUALITIES,
    ImagesFields,
    TextureFields,
    as_validation_error,
    images_params,
    texture_params,
)
from engine.params import artifact_media_type as artifact_media_type
from engine.registry import AUTO, IMAGES, auto_candidates, names

STATUSES = ("queued", "running", "succeeded", "failed", "canceled")
Status = Literal["queued", "running", "succeeded", "failed", "canceled"]
EVENTS = ("status", "stage", "progress", "log", "terminal")


ModelName = Literal[(AUTO, *MODELS)]  # type: ignore[valid-type]  # one home: engine.registry
ImagesModelName = Literal[(AUTO, *names(IMAGES))]  # type: ignore[valid-type]
AUTO_TEXT = "auto: the server's MESHTEX_DEFAULT_MODEL, else the first that its workers run of " + ", ".join(
    s.name for s in auto_candidates()
)


class TextureJobParams(TextureFields):
    """The engine's texturing parameters (declared once, in engine.params) and the model to run, checked
    as the engine checks them, presets filled and the backend's rules kept, before a job is queued."""

    model: ModelName = Field(default=AUTO, description=f"the backend (GET /v1/models); {AUTO_TEXT}")

    @model_validator(mode="after")
    def _engine_accepts(self) -> TextureJobParams:
        """What the worker would refuse (engine.params.texture_params), under each preset it may pick."""
        for quality in (self.quality,) if self.quality else QUALITIES:
            try:
                texture_params(self, self.model, quality)
            except ParamError as exc:
                raise as_validation_error(exc, type(self).__name__) from None
        return self


class ImagesJobParams(ImagesFields):
    """Consistent 2D diffusion (Alg. 1): N prompts, a centred shared square (half the resolution when
    ``center_crop`` is unset) or an uploaded mask; checked as the engine checks them."""

    model: ImagesModelName = Field(
        default=AUTO, description=f"the backend, one with the images capability; {AUTO_TEXT}"
    )

    @model_validator(mode="after")
    def _engine_accepts(self) -> ImagesJobParams:
        """What the worker would refuse (engine.params.images_params)."""
        try:
            images_params(self, self.model)
        except ParamError as exc:
            raise as_validation_error(exc, type(self).__name__) from None
        return self


class Progress(BaseModel):
    stage: str | None = None
    step: int = 0
    total: int = 0
    fraction: float = 0.0
    eta_s: float | None = None


class JobErrorInfo(BaseModel):
    code: str
    message: str


class JobWarning(BaseModel):
    """Something about an accepted job that its owner should know before it runs (it still runs)."""

    code: str = Field(description="stable: texture_size_beyond_views")
    message: str
    texture_size: int | None = None
    suggested_texture_size: int | None = None
    texels_per_pixel: float | None = None
    bake_and_export_seconds: float | None = Field(
        None, description="estimated, at the model's measured rates"
    )
    suggested_bake_and_export_seconds: float | None = None
    bake_bytes: int | None = Field(None, description="the bake's memory, typically (estimated)")


JobKind = Literal["texture", "images"]
JobStep = Literal["prep", "gpu"]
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
    warnings: list[JobWarning] = Field([], description="what the owner should know about the request")
    error: JobErrorInfo | None = None
    artifacts: dict[str, str] = {}
    metrics: dict | None = None
    attempts: int = 0
    step: JobStep | None = Field(
        None,
        description="With a preparation queue (MESHTEX_PREP_QUEUE_NAME): the texture job's step, 'prep' "
        "(load, validate, UVs, on a CPU host) or 'gpu' (the model work and the bake); null when it runs in "
        "one go",
    )
    prep_attempts: int | None = Field(None, description="Claims of the preparation step (after it handed on)")
    webhook_url: str | None = None
    cancel_requested: bool = Field(
        False, description="a cancel was asked for; a running job ends canceled at its next step"
    )
    links: dict[str, str] = {}


class MaterialInfo(BaseModel):
    index: int = Field(description="the material's place in the file (an OBJ's usemtl slot, a glTF material)")
    name: str = Field(description="its name in the file, as the materials parameter takes it")


class MeshInspection(BaseModel):
    """What an uploaded mesh holds, for a form to offer before it submits."""

    input_name: str | None = None
    size_bytes: int
    materials: list[MaterialInfo] | None = Field(
        description="the file's materials, in its order (null: the reader could not list them)"
    )


class JobList(BaseModel):
    items: list[JobPublic]
    next_cursor: str | None = None


class ModelInfo(BaseModel):
    name: str
    available: bool
    detail: str = ""
    description: str = Field("", description="what the backend is, and what it is for")
    capabilities: list[str] = Field(
        [], description="the jobs it runs: texture (a mesh, Alg. 3), images (Alg. 1, no mesh)"
    )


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
    materials: list[dict] | None = Field(
        default=None,
        description="unknown_material and empty_selection: the materials the file has, {index, name}",
    )


class Health(BaseModel):
    status: str
    checks: dict[str, str] = {}
