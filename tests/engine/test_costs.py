"""The cost model: advice on a texture finer than the views resolve."""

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
