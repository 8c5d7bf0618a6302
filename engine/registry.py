"""The backend registry: each diffusion backend's name, description, capabilities, the rules its jobs
keep and its loaders (dotted paths, resolved lazily by :mod:`engine.backends.loading`). No torch: the
parameters (:mod:`engine.params`), the API's model choices and ``GET /v1/models`` read it too.

A new backend is one entry here and its loader in ``engine/backends/``."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

from engine.errors import ParamError

TEXTURE = "texture"  # texturing a mesh (Alg. 3)
IMAGES = "images"  # consistent 2D diffusion (Alg. 1), no mesh
CAPABILITIES = (TEXTURE, IMAGES)  # "intrinsics" comes with the materials issue
AUTO = "auto"  # a job's model name for "what this server runs" (decided by the worker)


@dataclass(frozen=True)
class BackendSpec:
    """One backend. ``loader`` and ``images_loader`` are ``"module:function"`` paths taking a
    :class:`engine.backends.base.LoadRequest` (the images loader returns the backend and its warnings);
    ``weights``, a ``"module:function"`` of the model path saying whether its weights are on this
    machine (None: it needs none); ``auto``, its rank among what model ``auto`` may mean (lower first,
    None: never); ``reference``: it paints a reference mesh (built per job on the job's own mesh)."""

    name: str
    description: str
    capabilities: frozenset[str]
    loader: str
    images_loader: str | None = None
    weights: str | None = None
    schedulers: tuple[str, ...] | None = None  # the schedulers it runs (None: every one)
    resolution_multiple: int = 64  # a view's side must be a multiple of this
    reference: bool = False
    auto: int | None = None
    default_quality: str = "standard"  # the preset of jobs that name none (MESHTEX_DEFAULT_QUALITY auto)
    warning: str | None = None  # said when a worker loads it

    def can(self, capability: str) -> bool:
        return capability in self.capabilities


BACKENDS: dict[str, BackendSpec] = {
    spec.name: spec
    for spec in (
        BackendSpec(
            name="sd2-depth",
            description="Stable Diffusion 2 depth, the paper's model: real textures (its weights on the "
            "worker: MESHTEX_MODEL_PATH or the Hugging Face cache)",
            capabilities=frozenset({TEXTURE, IMAGES}),
            loader="engine.backends.sd2:load",
            images_loader="engine.backends.sd2:load_images",
            weights="engine.backends.sd2:has_weights",
            auto=0,
        ),
        BackendSpec(
            name="tiny",
            description="a small SD2-shaped network with random weights: a job ends in seconds and makes "
            "noise; for tests and CPU hosts without the weights, not for textures",
            capabilities=frozenset({TEXTURE, IMAGES}),
            loader="engine.backends.tiny:load",
            images_loader="engine.backends.tiny:load_images",
            resolution_multiple=16,
            auto=1,
            default_quality="draft",
            warning="it makes noise, not textures (no SD2-depth weights here); draft keeps a first job "
            "to seconds",
        ),
        BackendSpec(
            name="oracle",
            description="a test instrument: it paints the uploaded mesh's own texture back (its answer "
            "is known), to measure the pipeline; not for textures",
            capabilities=frozenset({TEXTURE}),
            loader="engine.backends.oracle:load",
            # its answer is DDIM's deterministic trajectory to its reference
            schedulers=("ddim",),
            resolution_multiple=8,
            reference=True,
        ),
    )
}


def names(capability: str | None = None) -> tuple[str, ...]:
    """The backends' names in the registry's order (those with ``capability``, when given)."""
    return tuple(n for n, s in BACKENDS.items() if capability is None or s.can(capability))


def backend_spec(model: str, capability: str | None = None) -> BackendSpec:
    """The entry of ``model`` (a spec such as ``oracle:PATH`` names its part before the colon):
    :class:`ParamError` naming the choices for a name the registry lacks or without ``capability``."""
    name = model.partition(":")[0]
    spec = BACKENDS.get(name)
    if spec is None or (capability is not None and not spec.can(capability)):
        choices = names(capability)
        what = f"{capability} " if capability else ""
        raise ParamError(
            f"model must be one of {', '.join(choices)} for {what}jobs, got {model!r}",
            errors=[{"field": "model", "message": f"one of {', '.join(choices)}", "type": "model"}],
        )
    return spec


def auto_candidates(capability: str = TEXTURE) -> tuple[BackendSpec, ...]:
    """What model ``auto`` may mean, first choice first (the last needs no weights)."""
    ranked = [s for s in BACKENDS.values() if s.auto is not None and s.can(capability)]
    return tuple(sorted(ranked, key=lambda s: s.auto))


def quick_model(capability: str = TEXTURE) -> str:
    """The backend that needs no weights and ends a job in seconds (the last of :func:`auto_candidates`):
    what the tests, the benchmarks and CPU hosts without weights run."""
    return auto_candidates(capability)[-1].name


def default_quality(model: str, configured: str = AUTO) -> str:
    """The preset of a job that names none: ``configured`` (``MESHTEX_DEFAULT_QUALITY``), else the
    model's own (``standard`` for ``auto``, which the worker decides)."""
    if configured != AUTO:
        return configured
    return "standard" if model == AUTO else backend_spec(model).default_quality


def check_backend(
    model: str, *, scheduler: str | None = None, resolution: int | None = None, capability: str = TEXTURE
) -> None:
    """The rules a job's parameters keep with its backend: a scheduler it runs, a view side it takes.
    ``auto`` keeps those of every backend it may mean. :class:`ParamError` names the field."""
    specs: Iterable[BackendSpec] = (
        auto_candidates(capability) if model == AUTO else (backend_spec(model, capability),)
    )
    for spec in specs:
        if scheduler is not None and spec.schedulers is not None and scheduler not in spec.schedulers:
            _refuse(
                "scheduler",
                f"the {spec.name} backend runs with {' or '.join(spec.schedulers)}, got {scheduler!r}",
            )
        if resolution is not None and resolution % spec.resolution_multiple:
            _refuse(
                "resolution",
                f"must be a multiple of {spec.resolution_multiple} for {spec.name}, got {resolution}",
            )


def _refuse(field: str, reason: str) -> None:
    raise ParamError(
        f"{field}: {reason}", errors=[{"field": field, "message": reason, "type": "unsupported_by_model"}]
    )
