"""The diffusion schedulers, built by name for every backend: Stable Diffusion 2's DDIM noise schedule
(:func:`sd2_ddim`) and :func:`make_scheduler`, which sets each kind up to step from the sample the
pipeline gives it. diffusers is imported when one is built."""

from __future__ import annotations

from engine.params import BOUNDS, SCHEDULERS


def sd2_ddim(prediction_type: str = "epsilon"):
    """DDIM with Stable Diffusion 2's noise schedule (scaled linear betas 0.00085 to 0.012)."""
    from diffusers import DDIMScheduler

    return DDIMScheduler(
        beta_start=0.00085,
        beta_end=0.012,
        beta_schedule="scaled_linear",
        clip_sample=False,
        set_alpha_to_one=False,
        steps_offset=1,
        prediction_type=prediction_type,
    )


def make_scheduler(name: str, config):
    """A diffusers scheduler by name, built from a model's scheduler config, set up so that its
    ``step()`` advances the sample it is given: the pipeline passes the rendered, fused latents there,
    and a sampler that rebuilds its state from its own history would undo the fusion. So DDIM never
    clips (whatever the snapshot's file says), and UniPC runs its predictor only: its corrector
    recomputes the sample from its own ``last_sample``. Euler and DPM-Solver++ step from the sample
    given (``tests/engine/backends/test_backends.py`` checks each)."""
    from diffusers import (
        DDIMScheduler,
        DPMSolverMultistepScheduler,
        EulerDiscreteScheduler,
        UniPCMultistepScheduler,
    )

    classes = {
        "ddim": DDIMScheduler,
        "euler": EulerDiscreteScheduler,
        "dpmsolver++": DPMSolverMultistepScheduler,
        "unipc": UniPCMultistepScheduler,
    }
    if name not in classes:
        raise ValueError(f"scheduler must be one of {SCHEDULERS}, got {name!r}")
    overrides: dict = {}
    if name == "ddim":
        overrides = {"clip_sample": False, "thresholding": False}
    elif name == "unipc":
        overrides = {"disable_corrector": list(range(int(BOUNDS["steps"][1]) + 1))}
    return classes[name].from_config(config, **overrides)
