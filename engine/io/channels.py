"""The material channels a result can carry, as data: where each goes in glTF, the MTL and USD.

A channel added here (or with :func:`register`) reaches every writer: the GLB, the OBJ zip and the
USDZ read this table, never a channel's name. Textures are (C, T, T) in [0, 1] (float) or uint8, C
being the channel's ``components``.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Channel:
    """One material channel. name: its key in a look's textures and its file-name suffix (none for
    ``base_color``). components: 3 (colour) or 1 (a scalar map). srgb: colour data (sRGB in every
    format) or linear data. gltf: the path of its texture info in a glTF material (e.g.
    ``("pbrMetallicRoughness", "baseColorTexture")``), a texture of its own (channels that glTF packs
    into one, as metallicRoughness does, need the GLB writer to pack them first); gltf_factor: (path,
    value) of the factor a texture of it is multiplied by, set so the texture holds the value. mtl: its
    MTL map statement. usd: its ``UsdPreviewSurface`` input."""

    name: str
    components: int
    srgb: bool
    gltf: tuple[str, ...]
    mtl: str
    usd: str
    gltf_factor: tuple[tuple[str, ...], object] | None = None


BASE_COLOR = "base_color"

CHANNELS: dict[str, Channel] = {}


def register(channel: Channel) -> Channel:
    """Add ``channel`` to the table every writer reads (a name registered again is replaced)."""
    CHANNELS[channel.name] = channel
    return channel


def unregister(name: str) -> None:
    """Take a channel out of the table (the base colour stays)."""
    if name != BASE_COLOR:
        CHANNELS.pop(name, None)


def channel(name: str) -> Channel:
    """The channel of ``name``; a name no writer knows is a :class:`KeyError` naming the known ones."""
    try:
        return CHANNELS[name]
    except KeyError:
        raise KeyError(f"no channel {name!r}: the channels are {sorted(CHANNELS)}") from None


register(
    Channel(
        BASE_COLOR,
        components=3,
        srgb=True,
        gltf=("pbrMetallicRoughness", "baseColorTexture"),
        gltf_factor=(("pbrMetallicRoughness", "baseColorFactor"), [1.0, 1.0, 1.0, 1.0]),
        mtl="map_Kd",
        usd="diffuseColor",
    )
)
