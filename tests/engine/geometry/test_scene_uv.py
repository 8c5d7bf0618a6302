"""A scene's output UVs: the per-primitive pass polls cancel and the deadline, and instances are
found through one index, not a scan a primitive."""

from __future__ import annotations

import pytest

from engine.errors import CanceledError
from engine.geometry.scene_uv import plan_scene_uv
from engine.io.mesh import load_mesh
from service.testing.hostile_corpus import textured_scene_glb


@pytest.fixture(scope="module")
def scene_mesh(tmp_path_factory):
    path = tmp_path_factory.mktemp("scene") / "many.glb"
    path.write_bytes(textured_scene_glb(primitives=40, nodes=3))
    return load_mesh(path)


def test_the_per_primitive_pass_stops_at_a_cancel(glctx, scene_mesh, monkeypatch):
    drawn = []
    monkeypatch.setattr(
        "engine.geometry.scene_uv.uv_quality", lambda ctx, uv, faces: (drawn.append(1), (0.5, 0.0))[1]
    )
    asked = []

    def should_cancel() -> bool:
        asked.append(1)
        return len(asked) > 5

    with pytest.raises(CanceledError):
        plan_scene_uv(scene_mesh, "auto", glctx, should_cancel=should_cancel)
    assert len(drawn) == 5  # not the 40 primitives' rasters


def test_every_instance_of_a_primitive_is_placed_from_the_index(glctx, scene_mesh):
    scene = scene_mesh.scene
    assert len(scene.primitives) == 40 and len(scene.instances) == 120
    for k in (0, 17, 39):
        assert scene.instances_of(k) == tuple(i for i in scene.instances if i.primitive == k)
    plan = plan_scene_uv(scene_mesh, "auto", glctx)
    assert all(entry["instances"] == 3 for entry in plan.report(scene))
    assert (plan.face_target == 0).all()  # every placed face keeps its own UVs, in material 0
