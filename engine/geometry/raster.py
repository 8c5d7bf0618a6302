"""Stage 4, rasterize: per-view G-buffers through moderngl on a headless EGL context.

One :class:`GLContext` per process, created by the caller and passed to every call (Mesa llvmpipe on CPU
machines, the NVIDIA driver on GPU hosts). Images are returned top row first: pixel (row 0, col 0) is the
top-left of the view, image right is the camera's ``right`` and image up its ``up``.
"""

from __future__ import annotations

import functools
import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from engine.errors import MeshError, RenderContextError
from engine.geometry.cameras import CAMERA_DISTANCE, Camera

EGL_PACKAGES = "libegl1 libegl-mesa0 libgl1-mesa-dri"

_VIEW_VS = """
#version 330
uniform mat4 mvp;
uniform mat4 view;
in vec3 in_pos;
in vec2 in_uv;
out vec2 v_uv;
out float v_depth;
void main() {
    v_uv = in_uv;
    v_depth = -(view * vec4(in_pos, 1.0)).z;
    gl_Position = mvp * vec4(in_pos, 1.0);
}
"""

_VIEW_FS = """
#version 330
in vec2 v_uv;
in float v_depth;
layout(location = 0) out vec4 out_uvd;
layout(location = 1) out int out_face;
void main() {
    out_uvd = vec4(v_uv, v_depth, 1.0);
    out_face = gl_PrimitiveID + 1;  // 0 marks the background: an integer clear writes float bits
}
"""

_UV_VS = """
#version 330
in vec2 in_uv;
void main() { gl_Position = vec4(in_uv * 2.0 - 1.0, 0.0, 1.0); }
"""

_UV_FS = """
#version 330
layout(location = 0) out float out_count;
layout(location = 1) out int out_face;
void main() {
    out_count = 1.0;
    out_face = gl_PrimitiveID + 1;
}
"""


EGL_EXTENSIONS = 0x3055
EGL_CUDA_DEVICE_NV = 0x323A
EGL_DRM_DEVICE_FILE_EXT = 0x3233


@dataclass(frozen=True)
class EGLDevice:
    """One device of ``eglQueryDevicesEXT``, in its order (the ``device_index`` moderngl takes).

    cuda_device: the CUDA ordinal the NVIDIA driver reports for it (EGL_NV_device_cuda), else None.
    drm_file: its DRM node (EGL_EXT_device_drm), else None. extensions: the device's extension string.
    """

    index: int
    cuda_device: int | None
    drm_file: str | None
    extensions: str


def egl_devices(libegl: str | None = None) -> list[EGLDevice]:
    """The EGL devices of this host (empty when EGL or its device enumeration is missing)."""
    import ctypes
    import ctypes.util

    try:
        lib = ctypes.CDLL(libegl or ctypes.util.find_library("EGL") or "libEGL.so.1")
        proc = lib.eglGetProcAddress
        proc.restype, proc.argtypes = ctypes.c_void_p, [ctypes.c_char_p]
        addr = {name: proc(name.encode()) for name in ("eglQueryDevicesEXT", "eglQueryDeviceAttribEXT")}
        addr["eglQueryDeviceStringEXT"] = proc(b"eglQueryDeviceStringEXT")
        if not all(addr.values()):
            return []
        query = ctypes.CFUNCTYPE(
            ctypes.c_uint, ctypes.c_int, ctypes.POINTER(ctypes.c_void_p), ctypes.POINTER(ctypes.c_int)
        )(addr["eglQueryDevicesEXT"])
        attrib = ctypes.CFUNCTYPE(
            ctypes.c_uint, ctypes.c_void_p, ctypes.c_int, ctypes.POINTER(ctypes.c_ssize_t)
        )(addr["eglQueryDeviceAttribEXT"])
        string = ctypes.CFUNCTYPE(ctypes.c_char_p, ctypes.c_void_p, ctypes.c_int)(
            addr["eglQueryDeviceStringEXT"]
        )
        count = ctypes.c_int(0)
        if not query(0, None, ctypes.byref(count)) or count.value <= 0:
            return []
        handles = (ctypes.c_void_p * count.value)()
        if not query(count.value, handles, ctypes.byref(count)):
            return []
        out = []
        for i in range(count.value):
            ext = (string(handles[i], EGL_EXTENSIONS) or b"").decode(errors="replace")
            cuda = drm = None
            value = ctypes.c_ssize_t(-1)
            if "EGL_NV_device_cuda" in ext and attrib(handles[i], EGL_CUDA_DEVICE_NV, ctypes.byref(value)):
                cuda = int(value.value)
            if "EGL_EXT_device_drm" in ext:
                raw = string(handles[i], EGL_DRM_DEVICE_FILE_EXT)
                drm = raw.decode(errors="replace") if raw else None
            out.append(EGLDevice(i, cuda, drm, ext))
        return out
    except (OSError, AttributeError, TypeError):
        return []


def egl_device_index(device: str | None, devices: Sequence[EGLDevice]) -> int | None:
    """The EGL device index to render on for a torch device string: for ``cuda`` / ``cuda:N`` the EGL
    device whose CUDA ordinal is N (0 for plain ``cuda``), else None (no such EGL device: the caller
    says so); for ``cpu`` or None, 0, the first device (Mesa's on a host without a GPU)."""
    if not device or not device.startswith("cuda"):
        return 0
    _, _, num = device.partition(":")
    try:
        ordinal = int(num) if num else 0
    except ValueError as exc:
        raise ValueError(f"device must be cpu, cuda or cuda:N, got {device!r}") from exc
    for d in devices:
        if d.cuda_device == ordinal:
            return d.index
    return None


class GLContext:
    """A headless OpenGL 3.3+ context with its compiled programs; not thread-safe, one per process.

    device: the torch device it was opened for (None: no preference); device_index: its EGL device.
    """

    def __init__(self, ctx, *, device: str | None = None, device_index: int = 0) -> None:
        self.ctx = ctx
        self.device, self.device_index = device, device_index
        self._programs: dict[str, object] = {}
        with ctx:  # read once, on the creating thread: other threads never make this context current
            self._renderer = str(ctx.info.get("GL_RENDERER", "unknown"))

    @classmethod
    def create(
        cls, backend: str = "egl", device_index: int | None = None, *, device: str | None = None
    ) -> GLContext:
        """Create a standalone context; a missing EGL raises :class:`RenderContextError`.

        ``device`` (a torch device string such as ``cuda:1``) picks the EGL device on the same GPU;
        without a match (no NVIDIA EGL) the first device is used, and :attr:`on_requested_gpu` is False.
        An explicit ``device_index`` wins."""
        try:
            import moderngl
        except ImportError as exc:  # pragma: no cover - a dependency of the package
            raise RenderContextError(f"moderngl is not installed: {exc}") from exc
        if device_index is None:
            device_index = egl_device_index(device, egl_devices()) if backend == "egl" else 0
            device_index = 0 if device_index is None else device_index
        try:
            kwargs = {"standalone": True, "backend": backend}
            if backend == "egl" and device_index:
                kwargs["device_index"] = device_index
            ctx = moderngl.create_context(**kwargs)
        except Exception as exc:
            raise RenderContextError(
                f"no headless OpenGL context ({backend}): {exc}. On Debian/Ubuntu install the EGL "
                f"packages: apt-get install {EGL_PACKAGES} (on NVIDIA hosts, the driver's EGL)"
            ) from exc
        return cls(ctx, device=device, device_index=device_index)

    @property
    def software(self) -> bool:
        """True on a CPU rasterizer (Mesa llvmpipe / softpipe / swrast)."""
        name = self.renderer.lower()
        return any(s in name for s in ("llvmpipe", "softpipe", "swrast", "software"))

    @property
    def on_requested_gpu(self) -> bool:
        """False when a CUDA device was asked for and the context is not on a GPU."""
        return not (self.device or "").startswith("cuda") or not self.software

    @property
    def renderer(self) -> str:
        return self._renderer

    def program(self, name: str):
        if name not in self._programs:
            vs, fs = {"view": (_VIEW_VS, _VIEW_FS), "uv": (_UV_VS, _UV_FS)}[name]
            self._programs[name] = self.ctx.program(vertex_shader=vs, fragment_shader=fs)
        return self._programs[name]

    def release(self) -> None:
        with self.ctx:
            for prog in self._programs.values():
                prog.release()
            self._programs.clear()
        self.ctx.release()


@dataclass(frozen=True)
class GBuffers:
    """Rasterized buffers of N views at H x W (row 0 on top), on the CPU.

    uv: (N, H, W, 2) float32 texture coordinates (OpenGL convention, v up); 0 off the mesh.
    position: (N, H, W, 3) float32 normalized-space positions, 0 off the mesh. normal: (N, H, W, 3)
    float32 unit geometric face normals (right-hand winding), 0 off the mesh.
    depth: (N, H, W) float32 distance from the camera plane, 0 off the mesh.
    mask: (N, H, W) bool on-mesh pixels. face_id: (N, H, W) int64 input face index, -1 off the mesh.
    view_dirs: (N, 3) float32 unit directions from the origin towards each camera.
    """

    uv: torch.Tensor
    position: torch.Tensor
    normal: torch.Tensor
    depth: torch.Tensor
    mask: torch.Tensor
    face_id: torch.Tensor
    view_dirs: torch.Tensor

    @property
    def num_views(self) -> int:
        return int(self.mask.shape[0])

    @property
    def resolution(self) -> int:
        return int(self.mask.shape[1])


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F, 3) unit normals by the right-hand rule; zero for degenerate faces."""
    tri = vertices[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return np.where(length > 0, n / np.maximum(length, 1e-30), 0.0)


def _made_current(fn):
    """Run a GL function with its context current: a process may hold several contexts (a worker
    thread each, a test's own), and the last one created is current until another is entered."""

    @functools.wraps(fn)
    def wrapper(glctx: GLContext, *args, **kwargs):
        with glctx.ctx:
            return fn(glctx, *args, **kwargs)

    return wrapper


@_made_current
def rasterize(
    glctx: GLContext,
    vertices: np.ndarray | torch.Tensor,
    faces: np.ndarray | torch.Tensor,
    cameras: Sequence[Camera],
    resolution: int,
    *,
    uv: np.ndarray | torch.Tensor | None = None,
    face_mask: np.ndarray | None = None,
) -> GBuffers:
    """Rasterize a normalized mesh from every camera in one call.

    vertices: (V, 3) normalized positions. faces: (F, 3). uv: (V, 2) or None. face_mask: (F,) bool, the
    faces to draw (degenerate ones excluded); face ids keep the input's numbering.
    """
    if not 1 <= resolution <= 4096:
        raise ValueError(f"resolution must be in [1, 4096], got {resolution}")
    if not cameras:
        raise ValueError("cameras must hold at least one camera")
    v = np.asarray(vertices, dtype=np.float32)
    f = np.asarray(faces, dtype=np.int64)
    keep = np.arange(len(f)) if face_mask is None else np.flatnonzero(np.asarray(face_mask))
    fk = f[keep]
    uvs = np.zeros((len(v), 2), np.float32) if uv is None else np.nan_to_num(np.asarray(uv, np.float32))
    soup = np.concatenate([v[fk].reshape(-1, 3), uvs[fk].reshape(-1, 2)], axis=1).astype(np.float32)
    # a face of area a (the normalized mesh, in a view about 2 units wide) fills about a / 4 of the
    # frame; counted at a whole frame per unit of area, to be safe
    tri = v[fk].astype(np.float64)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    batches = draw_batches(np.minimum(area, 1.0) * resolution * resolution + 1.0)  # clipped to the frame

    ctx = glctx.ctx
    prog = glctx.program("view")
    size = (resolution, resolution)
    uvd_tex = ctx.texture(size, 4, dtype="f4")
    face_tex = ctx.texture(size, 1, dtype="i4")
    depth_rb = ctx.depth_renderbuffer(size)
    fbo = ctx.framebuffer(color_attachments=[uvd_tex, face_tex], depth_attachment=depth_rb)
    vbo = ctx.buffer(soup.tobytes()) if len(soup) else None
    vao = ctx.vertex_array(prog, [(vbo, "3f 2f", "in_pos", "in_uv")]) if vbo is not None else None
    n = len(cameras)
    out_uvd = np.empty((n, resolution, resolution, 4), np.float32)
    out_face = np.empty((n, resolution, resolution), np.int32)
    try:
        fbo.use()
        ctx.viewport = (0, 0, resolution, resolution)
        ctx.enable(ctx.DEPTH_TEST)
        ctx.disable(ctx.CULL_FACE | ctx.BLEND)
        for i, cam in enumerate(cameras):
            view = cam.view_matrix()
            fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
            if vao is not None:
                prog["mvp"].write((cam.projection_matrix() @ view).T.astype("f4").tobytes())
                prog["view"].write(view.T.astype("f4").tobytes())
                for first, count in batches:  # short draws: the GIL is free between them
                    vao.render(first=3 * first, vertices=3 * count)
                    ctx.finish()
            out_uvd[i] = np.frombuffer(uvd_tex.read(), np.float32).reshape(resolution, resolution, 4)
            out_face[i] = np.frombuffer(face_tex.read(), np.int32).reshape(resolution, resolution)
    finally:
        for obj in (vao, vbo, fbo, depth_rb, uvd_tex, face_tex):
            if obj is not None:
                obj.release()
    out_uvd, out_face = out_uvd[:, ::-1], out_face[:, ::-1]  # GL rows start at the bottom
    prim = out_face.astype(np.int64) - 1
    mask = prim >= 0
    face_id = np.where(mask, keep[np.clip(prim, 0, None)] if len(keep) else -1, -1)
    # Faces are flat and cameras orthographic: normal and position follow from face id and depth.
    normals = np.concatenate(
        [face_normals(v.astype(np.float64), f).astype(np.float32), np.zeros((1, 3), "f4")]
    )
    normal = normals[np.where(mask, face_id, len(f))]
    position = _unproject(cameras, out_uvd[..., 2], resolution) * mask[..., None]
    return GBuffers(
        uv=torch.from_numpy(np.ascontiguousarray(out_uvd[..., :2])),
        position=torch.from_numpy(position),
        normal=torch.from_numpy(normal),
        depth=torch.from_numpy(np.ascontiguousarray(out_uvd[..., 2] * mask)),
        mask=torch.from_numpy(np.ascontiguousarray(mask)),
        face_id=torch.from_numpy(np.ascontiguousarray(face_id)),
        view_dirs=torch.from_numpy(np.asarray([c.direction for c in cameras], np.float32)),
    )


def _unproject(cameras: Sequence[Camera], depth: np.ndarray, resolution: int) -> np.ndarray:
    """(N, H, W, 3) normalized-space points at pixel centres and the given depths."""
    centers = (np.arange(resolution, dtype=np.float32) + 0.5) / resolution * 2.0 - 1.0
    out = np.empty(depth.shape + (3,), np.float32)
    for i, cam in enumerate(cameras):
        d, r, u = (np.asarray(a, np.float32) for a in (cam.direction, cam.right, cam.up))
        x = centers[None, :, None] * cam.half_extent * r
        y = -centers[:, None, None] * cam.half_extent * u
        c = np.asarray(cam.center, np.float32)
        out[i] = c + d * CAMERA_DISTANCE + x + y - depth[i][..., None] * d
    return out


@dataclass(frozen=True)
class UVCoverage:
    """Triangles drawn in texture space at S x S (row 0 is v = 1).

    count: (S, S) float32 how many triangles cover each texel centre. face_id: (S, S) int64 the last
    face drawn there, -1 for none.
    """

    count: torch.Tensor
    face_id: torch.Tensor

    @property
    def mask(self) -> torch.Tensor:
        return self.count > 0


def wrapped_face_uvs(uv: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F, 3, 2) per-face UVs shifted by whole tiles so each face's centroid lies in [0, 1)."""
    tri = np.asarray(uv, np.float64)[faces]
    return tri - np.floor(tri.mean(axis=1, keepdims=True))


# a UV layout's triangles may cover its square this many times over (a sane one: about once; mirrored
# halves: twice); beyond it the layout is refused before any pixel is drawn
MAX_UV_OVERDRAW = 64.0
DRAW_FRAGMENTS = 1 << 24  # pixels one draw call may fill: the GL call holds the GIL while it runs


def uv_fragments(tri: np.ndarray, size: int) -> np.ndarray:
    """(F,) the texels each UV triangle (F, 3, 2) covers at ``size``, from its area (at least 1, at
    most the square: the viewport clips a triangle of a tiling layout, 0..10 say, to one tile)."""
    d1, d2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    area = np.minimum(0.5 * np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]), 1.0)
    return area * float(size) * float(size) + 1.0


def draw_batches(fragments: np.ndarray, per_draw: int = DRAW_FRAGMENTS) -> list[tuple[int, int]]:
    """(first triangle, count) runs whose fragments add up to about ``per_draw`` each, so that one
    long draw (many triangles over the same pixels) becomes many short ones: between them the other
    threads of the process (a worker's heartbeat, the API's event loop) get to run."""
    if not len(fragments):
        return []
    marks = np.arange(1, int(fragments.sum() // per_draw) + 1) * per_draw
    ends = np.searchsorted(np.cumsum(fragments), marks)
    cuts = sorted({0, *(int(e) + 1 for e in ends if e + 1 < len(fragments)), len(fragments)})
    return [(a, b - a) for a, b in itertools.pairwise(cuts)]


@_made_current
def rasterize_uv(glctx: GLContext, uv: np.ndarray, faces: np.ndarray, size: int) -> UVCoverage:
    """Rasterize the UV layout (wrapping UVs outside [0, 1]) and count the triangles over each texel.
    The texels to fill are counted first: a layout that covers its square more than
    :data:`MAX_UV_OVERDRAW` times is refused (``uv_overdraw``), and the draw runs in short batches."""
    if not 1 <= size <= 8192:
        raise ValueError(f"size must be in [1, 8192], got {size}")
    tris = wrapped_face_uvs(np.nan_to_num(uv), faces).astype(np.float32)
    fragments = uv_fragments(tris.astype(np.float64), size)
    cover = float((fragments - 1.0).sum()) / float(size * size)  # the triangles' areas, clipped
    if cover > MAX_UV_OVERDRAW:
        raise MeshError(
            f"the UV layout's {len(tris)} triangles cover its square {cover:.0f} times over (at most "
            f"{MAX_UV_OVERDRAW:.0f}): stacked copies of the same UVs; use uv=unwrap",
            code="uv_overdraw",
        )
    tri = tris.reshape(-1, 2)
    ctx = glctx.ctx
    prog = glctx.program("uv")
    count_tex = ctx.texture((size, size), 1, dtype="f4")
    face_tex = ctx.texture((size, size), 1, dtype="i4")
    fbo = ctx.framebuffer(color_attachments=[count_tex, face_tex])
    vbo = ctx.buffer(tri.tobytes())
    vao = ctx.vertex_array(prog, [(vbo, "2f", "in_uv")])
    try:
        fbo.use()
        ctx.viewport = (0, 0, size, size)
        ctx.disable(ctx.DEPTH_TEST | ctx.CULL_FACE)
        ctx.enable(ctx.BLEND)
        ctx.blend_func = ctx.ONE, ctx.ONE
        fbo.clear(0.0, 0.0, 0.0, 0.0)
        for first, n in draw_batches(fragments):
            vao.render(first=3 * first, vertices=3 * n)
            ctx.finish()  # the batch's pixels are filled here, and the GIL is free before the next
        ctx.disable(ctx.BLEND)
        count = np.frombuffer(count_tex.read(), np.float32).reshape(size, size)[::-1]
        face = np.frombuffer(face_tex.read(), np.int32).reshape(size, size)[::-1].astype(np.int64) - 1
    finally:
        for obj in (vao, vbo, fbo, count_tex, face_tex):
            obj.release()
    return UVCoverage(torch.from_numpy(count.copy()), torch.from_numpy(face.copy()))


def camera_depth_range() -> tuple[float, float]:
    """Distances from the camera plane that the normalized mesh can occupy."""
    return CAMERA_DISTANCE - 1.0, CAMERA_DISTANCE + 1.0
