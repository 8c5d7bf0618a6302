"""Cameras, rasterization (moderngl EGL), projection to and from texture space, UVs, the bake and renders."""
