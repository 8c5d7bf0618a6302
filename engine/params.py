"""Texturing parameters with their bounds. Plain Python (no torch), so the service can validate and
document requests with the same numbers the engine enforces."""

from __future__ import annotations

from dataclasses import dataclass

MODELS = ("sd2-depth", "tiny", "oracle")  # the diffusion backends, as jobs and GET /v1/models name them
LAYOUTS = ("sphere", "hemisphere", "ring", "list")
UV_MODES = ("auto", "keep", "unwrap")
SCHEDULERS = ("ddim", "euler", "dpmsolver++", "unipc")
BACKGROUNDS = ("noise", "fixed")
QUALITIES = ("draft", "standard", "high")
# the formats a job can write: model.glb, model.zip (OBJ + MTL + PNGs), texture.png, model.usdz
OUTPUT_FORMATS = ("glb", "zip", "png", "usdz")
DEFAULT_OUTPUTS = ("glb", "zip", "png")
OUTPUT_ARTIFACTS = {"glb": "model.glb", "zip": "model.zip", "png": "texture.png", "usdz": "model.usdz"}

# Each quality preset sets these together; a parameter given explicitly wins over its preset.
# standard is the paper's defaults; draft is for previews and CPU hosts; high for final assets.
PRESETS: dict[str, dict[str, int | str]] = {
    "draft": {
        "steps": 20,
        "views": 6,
        "resolution": 256,
        "invert_steps": 10,
        "texture_size": 512,
        "latent_texture_size": 96,
    },
    "standard": {
        "steps": 50,
        "views": 8,
        "resolution": 512,
        "invert_steps": 40,
        "texture_size": 1024,
        "latent_texture_size": "auto",
    },
    "high": {
        "steps": 75,
        "views": 16,
        "resolution": 512,
        "invert_steps": 80,
        "texture_size": 2048,
        "latent_texture_size": 196,
    },
}
PRESET_FIELDS = tuple(PRESETS["standard"])

# name: (low, high), inclusive
BOUNDS: dict[str, tuple[float, float]] = {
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
}
MAX_PROMPT = 1000


def preset_value(quality: str, name: str) -> int | str:
    """The value ``quality``'s preset gives ``name``."""
    if quality not in PRESETS:
        raise ValueError(f"quality must be one of {QUALITIES}, got {quality!r}")
    return PRESETS[quality][name]


@dataclass(frozen=True)
class TextureParams:
    """Every parameter of a texturing job, with its bounds (:meth:`check` raises ``ValueError``).

    ``quality`` fills the preset fields (steps, views, resolution, invert_steps, texture_size,
    latent_texture_size) left as None; explicit values win. ``view_chunk`` bounds how many views one
    batched op (UNet, decode, inversion backward) takes at once: "auto" sizes it from free device memory;
    it changes memory and speed, not the result. ``outputs``: the formats to write (OUTPUT_FORMATS);
    previews, metrics and the manifest are always written.
    """

    prompt: str
    negative_prompt: str = ""
    quality: str = "standard"
    seed: int = 0
    steps: int | None = None
    guidance_scale: float = 7.5
    scheduler: str = "ddim"
    eta: float = 0.0
    views: int | None = None
    camera_layout: str = "sphere"
    angles: tuple[tuple[float, float], ...] | None = None
    front_weight: float = 1.0
    view_prompts: bool = True
    sh_order: int = 1
    alpha: float = 0.9
    latent_texture_size: int | str | None = None
    weight_power: float = 1.0
    resolution: int | None = None
    texture_size: int | None = None
    uv: str = "auto"
    background: str = "noise"
    invert: bool = True
    invert_steps: int | None = None
    invert_lr: float = 0.02
    invert_tol: float = 1e-3
    invert_texture_size: int = 512
    view_chunk: int | str = "auto"
    outputs: tuple[str, ...] = DEFAULT_OUTPUTS
    # seconds an unwrap may take (xatlas within it, else a projection atlas): a host setting, not a
    # job parameter (MESHTEX_UV_BUDGET_S on workers)
    uv_budget_s: float = 60.0

    def __post_init__(self) -> None:
        for name in PRESET_FIELDS:
            if getattr(self, name) is None:
                object.__setattr__(self, name, preset_value(self.quality, name))

    def check(self) -> None:
        def bound(name: str) -> None:
            lo, hi = BOUNDS[name]
            value = getattr(self, name)
            if not lo <= value <= hi:
                raise ValueError(f"{name} must be in [{lo}, {hi}], got {value!r}")

        if not isinstance(self.prompt, str) or not self.prompt.strip():
            raise ValueError("prompt must be a non-empty string")
        if len(self.prompt) > MAX_PROMPT or len(self.negative_prompt) > MAX_PROMPT:
            raise ValueError(f"prompt and negative_prompt must be at most {MAX_PROMPT} characters")
        bound("seed")
        bound("steps")
        bound("guidance_scale")
        bound("eta")
        bound("views")
        bound("front_weight")
        bound("alpha")
        bound("weight_power")
        bound("resolution")
        bound("texture_size")
        bound("invert_steps")
        bound("invert_lr")
        bound("invert_tol")
        bound("invert_texture_size")
        lo, hi = BOUNDS["view_chunk"]
        chunk = self.view_chunk
        if chunk != "auto" and not (isinstance(chunk, int) and lo <= chunk <= hi):
            raise ValueError(f"view_chunk must be 'auto' or in [1, 32], got {self.view_chunk!r}")
        if self.sh_order not in (0, 1, 2):
            raise ValueError(f"sh_order must be 0, 1 or 2, got {self.sh_order!r}")
        if self.camera_layout not in LAYOUTS:
            raise ValueError(f"camera_layout must be one of {LAYOUTS}, got {self.camera_layout!r}")
        if self.uv not in UV_MODES:
            raise ValueError(f"uv must be one of {UV_MODES}, got {self.uv!r}")
        outputs = tuple(self.outputs)
        if not outputs or len(set(outputs)) != len(outputs) or not set(outputs) <= set(OUTPUT_FORMATS):
            raise ValueError(f"outputs must be distinct formats among {OUTPUT_FORMATS}, got {self.outputs!r}")
        if not self.uv_budget_s > 0:
            raise ValueError(f"uv_budget_s must be > 0, got {self.uv_budget_s!r}")
        if self.scheduler not in SCHEDULERS:
            raise ValueError(f"scheduler must be one of {SCHEDULERS}, got {self.scheduler!r}")
        if self.background not in BACKGROUNDS:
            raise ValueError(f"background must be 'noise' or 'fixed', got {self.background!r}")
        if self.latent_texture_size != "auto" and not (
            isinstance(self.latent_texture_size, int)
            and BOUNDS["latent_texture_size"][0]
            <= self.latent_texture_size
            <= BOUNDS["latent_texture_size"][1]
        ):
            raise ValueError(
                f"latent_texture_size must be 'auto' or in [16, 2048], got {self.latent_texture_size!r}"
            )


def stage_work(p: TextureParams) -> dict[str, float]:
    """Units of work of each stage of a texturing job, in pipeline order, for a whole-job progress
    fraction and ETA: megapixels each stage pushes through its model or kernels (a worker learns each
    stage's seconds per unit for its model)."""
    mp = p.resolution * p.resolution / 1e6
    texture = (p.texture_size / 1024) ** 2
    inversion = (p.invert_steps if p.invert else 0) * p.views * mp
    return {
        "load": 1.0,
        "uv": 1.0,
        "cameras": 0.0,
        "rasterize": p.views * mp,
        "diffuse": p.steps * p.views * mp,
        "invert": inversion + 2 * p.views * mp,  # the decodes before and after
        "bake": p.views * mp + texture,
        "export": 1.0 + texture,
    }
