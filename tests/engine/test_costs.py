"""The cost model: advice on a texture finer than the views resolve, and the memory a job needs
whatever its chunks."""

from __future__ import annotations

from engine.costs import texture_size_advice
from engine.params import TextureParams


def test_a_texture_far_finer_than_the_views_gets_advice_with_its_cost():
    assert texture_size_advice(TextureParams(prompt="x")) is None  # standard: 1024 from 8 views at 512
    assert texture_size_advice(TextureParams(prompt="x", texture_size=2048)) is None
    advice = texture_size_advice(TextureParams(prompt="x", texture_size=4096))
    assert advice["code"] == "texture_size_beyond_views" and advice["suggested_texture_size"] == 2048
    assert advice["bake_and_export_seconds"] > advice["suggested_bake_and_export_seconds"] > 0
    assert advice["bake_bytes"] > 2**28 and "4096" in advice["message"] and "2048" in advice["message"]
    # more views resolve more: 32 views at 1024 px hold a 4096 texture
    assert (
        texture_size_advice(TextureParams(prompt="x", texture_size=4096, views=32, resolution=1024)) is None
    )
    # a model's measured rates give the seconds
    slow = texture_size_advice(TextureParams(prompt="x", texture_size=4096), {"bake": 10.0, "export": 1.0})
    assert slow["bake_and_export_seconds"] > 5 * advice["bake_and_export_seconds"]


def test_no_advice_when_the_texture_is_already_the_smallest_size():
    # 4 views at 128 px resolve less than 512, but 512 is the least the service makes
    assert texture_size_advice(TextureParams(prompt="x", views=4, resolution=128, texture_size=512)) is None
    advice = texture_size_advice(TextureParams(prompt="x", views=4, resolution=128, texture_size=1024))
    assert advice["suggested_texture_size"] == 512


GIB = 2**30


def test_the_memory_floor_counts_looks_latent_texels_and_material_textures():
    from engine.costs import memory_floor

    base = memory_floor(TextureParams(prompt="x"))
    assert base.peak < GIB  # the standard job fits any budget with room for its model
    # the case: 8 looks of an order-2 latent texture at 2048 (about 1.6 GB a look measured)
    looks = [{"name": f"v{i}", "prompt": "x"} for i in range(8)]
    huge = memory_floor(TextureParams(variants=looks, latent_texture_size=2048, sh_order=2))
    assert huge.stage() == "diffuse" and 11 * GIB < huge.diffuse < 16 * GIB
    one = memory_floor(TextureParams(prompt="x", latent_texture_size=2048, sh_order=2))
    assert huge.diffuse == 8 * one.diffuse
    # each material keeps its finished texture (uint8) until the export
    few, many = (memory_floor(TextureParams(prompt="x", texture_size=4096), m) for m in (2, 256))
    assert many.stage() == "bake" and many.bake - few.bake == 254 * 3 * 4096 * 4096
    # six references are held through the job (at most 2048 px a side once read), each with its view
    refs = [f"{a},0=r{a}.png" for a in range(0, 60, 10)]
    art = memory_floor(TextureParams(prompt="x", references=refs))
    assert 6 * 2048 * 2048 * 4 <= art.diffuse - base.diffuse < 6 * 2048 * 2048 * 4 + 6 * 2**20 * 16
    assert art.bake - base.bake > 6 * 2048 * 2048 * 4


def test_a_job_that_cannot_fit_its_room_is_refused_with_what_to_lower():
    import pytest

    from engine.costs import check_memory_fits
    from engine.errors import OverMemoryBudget

    check_memory_fits(TextureParams(prompt="x", texture_size=4096), 2, 3 * GIB)
    with pytest.raises(OverMemoryBudget, match=r"lower texture_size \(the mesh has 256 materials") as info:
        check_memory_fits(TextureParams(prompt="x", texture_size=4096), 256, 8 * GIB)
    assert info.value.code == "over_memory_budget" and "8.0 GiB" in info.value.message
    # a materials selection textures only what it chose
    check_memory_fits(TextureParams(prompt="x", texture_size=4096, materials=[0, 1]), 256, 3 * GIB)
    with pytest.raises(OverMemoryBudget, match="latent_texture_size"):
        check_memory_fits(TextureParams(prompt="x", latent_texture_size=2048, sh_order=2), 1, GIB)
