"""The backend registry: its entries resolve to loaders, its rules agree with the loaded backends, the
parameters and the API derive their model choices from it, and it loads without torch."""

from __future__ import annotations

import subprocess
import sys

import pytest

from engine.backends.loading import has_weights, load_backend, load_images_backend, resolve
from engine.errors import ParamError
from engine.io.samples import torus
from engine.params import MODELS
from engine.registry import (
    BACKENDS,
    CAPABILITIES,
    IMAGES,
    TEXTURE,
    auto_candidates,
    backend_spec,
    check_backend,
    default_quality,
    names,
    quick_model,
)


def test_every_entry_names_callable_loaders_and_known_capabilities():
    for spec in BACKENDS.values():
        assert spec.description and spec.capabilities <= set(CAPABILITIES)
        assert callable(resolve(spec.loader))
        if spec.can(IMAGES):
            assert callable(resolve(spec.images_loader or spec.loader))
        if spec.weights:
            assert callable(resolve(spec.weights))
    assert names() == MODELS and set(names(IMAGES)) < set(names(TEXTURE))


def test_auto_ends_on_a_backend_that_needs_no_weights():
    candidates = auto_candidates()
    assert candidates and candidates[-1].weights is None and quick_model() == candidates[-1].name
    assert has_weights(candidates[-1])
    assert default_quality(quick_model()) == BACKENDS[quick_model()].default_quality
    assert default_quality(quick_model(), "high") == "high" and default_quality("auto") == "standard"


def test_the_loaded_backends_keep_the_rules_the_registry_states():
    tiny = load_backend(quick_model())
    assert tiny.resolution_multiple == BACKENDS[quick_model()].resolution_multiple
    reference = next(s for s in BACKENDS.values() if s.reference)
    painter = load_backend(reference.name, reference=torus(segments=8, rings=4, texture_size=16))
    assert painter.resolution_multiple == reference.resolution_multiple
    images, warnings = load_images_backend(quick_model())
    assert not images.depth_conditioned and warnings == []


def test_a_reference_backend_needs_its_mesh_and_keeps_its_scheduler():
    reference = next(s for s in BACKENDS.values() if s.reference and s.schedulers)
    with pytest.raises(ValueError, match="reference mesh"):
        load_backend(reference.name)
    with pytest.raises(ParamError, match="scheduler") as err:
        load_backend(f"{reference.name}:x.glb", scheduler="euler")
    assert err.value.errors[0]["field"] == "scheduler"
    check_backend(reference.name, scheduler=reference.schedulers[0])


def test_unknown_names_and_missing_capabilities_name_the_choices():
    with pytest.raises(ParamError, match="model must be one of") as err:
        backend_spec("sd3")
    assert err.value.errors[0]["field"] == "model"
    no_images = next(n for n in names() if not BACKENDS[n].can(IMAGES))
    with pytest.raises(ParamError, match=", ".join(names(IMAGES))):
        backend_spec(no_images, IMAGES)


def test_the_registry_and_the_parameters_load_without_torch():
    code = "import sys, engine.registry, engine.params; assert 'torch' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)
