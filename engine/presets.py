"""The quality presets: each sets the costly parameters together (steps, views, resolution,
invert_steps, texture_size, latent_texture_size, fill_views); a parameter given explicitly wins over
its preset. standard is the paper's defaults; draft is for previews and CPU hosts; high for final
assets. :class:`engine.params.TextureParams` fills them."""

from __future__ import annotations

QUALITIES = ("draft", "standard", "high")

PRESETS: dict[str, dict[str, int | str]] = {
    "draft": {
        "steps": 20,
        "views": 6,
        "resolution": 256,
        "invert_steps": 10,
        "texture_size": 512,
        "latent_texture_size": 128,
        "fill_views": 0,
    },
    "standard": {
        "steps": 50,
        "views": 8,
        "resolution": 512,
        "invert_steps": 40,
        "texture_size": 1024,
        "latent_texture_size": "auto",
        "fill_views": "auto",
    },
    "high": {
        "steps": 75,
        "views": 16,
        "resolution": 512,
        "invert_steps": 80,
        "texture_size": 2048,
        "latent_texture_size": 196,
        "fill_views": "auto",
    },
}
PRESET_FIELDS = tuple(PRESETS["standard"])


def preset_description(name: str, what: str) -> str:
    """A preset field's description: what it is, and its value in each preset."""
    values = ", ".join(f"{q} {p[name]}" for q, p in PRESETS.items())
    return f"{what}; unset: from the quality preset ({values}), and a value given here wins"
