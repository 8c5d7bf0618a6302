"""The engine's own exceptions: each carries a stable ``code`` that the service maps to HTTP."""

from __future__ import annotations


class EngineError(Exception):
    """Base of every error the engine raises on purpose; ``code`` is stable across releases."""

    code = "engine_error"

    def __init__(self, message: str, *, code: str | None = None) -> None:
        super().__init__(message)
        if code is not None:
            self.code = code

    @property
    def message(self) -> str:
        return str(self.args[0]) if self.args else self.code


class ParamError(EngineError, ValueError):
    """A parameter is out of its bounds or choices; ``errors`` lists each {"field", "message", "type"}."""

    code = "invalid_params"

    def __init__(self, message: str, *, errors: list[dict[str, str]] | None = None) -> None:
        super().__init__(message)
        self.errors = errors or []


class MeshError(EngineError):
    """The uploaded mesh cannot be used (empty, unknown format, no faces, over a limit, ...)."""

    code = "invalid_mesh"


class UnsafePathError(MeshError):
    """A resource reference (mtllib, texture, glTF URI, zip member) points outside its bundle."""

    code = "unsafe_path"


class MaterialSelectionError(EngineError):
    """A ``materials`` selection names a material the mesh does not have, or selects no face.
    ``choices`` lists the (index, name) pairs the mesh has."""

    code = "unknown_material"

    def __init__(self, message: str, *, code: str | None = None, choices: list | None = None) -> None:
        super().__init__(message, code=code)
        self.choices = list(choices or [])


class UVError(EngineError):
    """UVs are missing, unusable, or the unwrapper failed."""

    code = "uv_failed"


class RenderContextError(EngineError):
    """No headless OpenGL (EGL) context could be created."""

    code = "gl_unavailable"


class CanceledError(EngineError):
    """The caller's cancel check asked the engine to stop."""

    code = "canceled"


class OverMemoryBudget(EngineError):
    """A job whose memory, estimated from its parameters, cannot fit the budget at any chunk size."""

    code = "over_memory_budget"
