"""The fast CPU rasteriser: OpenGL through ``moderngl`` on a headless EGL context (Mesa llvmpipe).

OpenGL only answers which face is visible per pixel: the projected vertices (computed in PyTorch, so
both backends share one projection) are uploaded as window coordinates with a depth that is affine in
inverse depth (so OpenGL's screen-linear depth interpolation is the exact perspective z-buffer), and
the fragment shader writes ``gl_PrimitiveID + 1`` into a 32-bit integer target. All poses of a batch
are drawn as tiles of one framebuffer in a single draw call, each triangle clipped to its pose's tile
(``gl_ClipDistance``); the primitive id then encodes pose and face. Barycentrics and features are then computed in
PyTorch (:mod:`nvsm.render.base`).
"""

from __future__ import annotations

import logging
import math
import threading

import numpy as np
import torch

from nvsm.render.base import check_mesh_inputs

log = logging.getLogger(__name__)

_VERTEX_SHADER = """
#version 330
in vec3 in_pos;            // (u, v) pixels inside the pose's tile, z in NDC
uniform vec2 tile_size;    // (W, H) of one tile
uniform vec2 fb_size;      // size of the whole framebuffer
uniform int n_verts;       // vertices per pose
uniform int cols;          // tiles per framebuffer row
out float gl_ClipDistance[4];
void main() {
    int b = gl_VertexID / n_verts;   // the pose: indices are offset by b * n_verts
    vec2 p = in_pos.xy + vec2(float(b % cols) * tile_size.x, float(b / cols) * tile_size.y);
    // clip every triangle to its own tile
    gl_ClipDistance[0] = in_pos.x;
    gl_ClipDistance[1] = tile_size.x - in_pos.x;
    gl_ClipDistance[2] = in_pos.y;
    gl_ClipDistance[3] = tile_size.y - in_pos.y;
    gl_Position = vec4(2.0 * p.x / fb_size.x - 1.0, 2.0 * p.y / fb_size.y - 1.0, in_pos.z, 1.0);
}
"""

_FRAGMENT_SHADER = """
#version 330
out int face_id;
void main() { face_id = gl_PrimitiveID + 1; }
"""

_MAX_FBO = 4096
_GL_CLIP_DISTANCE0 = 0x3000


def preload_triton() -> None:
    """Load triton's bundled LLVM before Mesa's llvmpipe loads its own.

    With the CUDA builds of torch, importing triton (which ``torch.optim`` and ``torch._dynamo`` do
    lazily) *after* an EGL context exists crashes the process (two LLVMs in one process, measured
    here: a segmentation fault in ``triton/knobs.py``). Loading it first is safe.
    """
    try:
        import triton._C.libtriton  # noqa: F401
    except Exception:  # triton absent (CPU-only torch): nothing to protect against
        pass


class GLUnavailable(RuntimeError):
    """Raised when no headless OpenGL context can be created."""


class GLRasterizer:
    """OpenGL (moderngl + EGL) visible-face rasteriser for CPU tensors.

    The context is created on first use and kept for the life of the object (about 0.3-0.8 s).
    Inputs on another device are moved to the CPU and the result moved back.

    Raises:
        GLUnavailable: at construction, if moderngl is missing or no EGL context can be made.
    """

    name = "gl"

    def __init__(self) -> None:
        preload_triton()
        try:
            import moderngl
        except ImportError as exc:  # pragma: no cover - depends on the machine
            raise GLUnavailable(f"moderngl is not installed ({exc})") from exc
        try:
            self.ctx = moderngl.create_standalone_context(backend="egl")
        except Exception as exc:  # pragma: no cover - depends on the machine
            raise GLUnavailable(f"no headless EGL OpenGL context: {exc}") from exc
        self._mgl = moderngl
        self.prog = self.ctx.program(vertex_shader=_VERTEX_SHADER, fragment_shader=_FRAGMENT_SHADER)
        self._fbo = None
        self._fbo_size: tuple[int, int] | None = None
        self._lock = threading.Lock()

    @property
    def renderer(self) -> str:
        return str(self.ctx.info.get("GL_RENDERER", "?"))

    def _framebuffer(self, size: tuple[int, int]):
        if self._fbo_size != size:
            if self._fbo is not None:
                self._fbo.release()
                self._color.release()
                self._depth.release()
            self._color = self.ctx.renderbuffer(size, components=1, dtype="i4")
            self._depth = self.ctx.depth_renderbuffer(size)
            self._fbo = self.ctx.framebuffer(color_attachments=[self._color], depth_attachment=self._depth)
            self._fbo_size = size
        return self._fbo

    @torch.no_grad()
    def face_index(
        self, uv: torch.Tensor, depth: torch.Tensor, faces: torch.Tensor, image_size: tuple[int, int]
    ) -> torch.Tensor:
        b, v, f = check_mesh_inputs(uv, depth, faces)
        h, w = int(image_size[0]), int(image_size[1])
        if h > _MAX_FBO or w > _MAX_FBO:
            raise ValueError(f"image_size: at most {_MAX_FBO} per side for the gl backend, got {(h, w)}")
        dev = uv.device
        uv_np = uv.detach().to("cpu", torch.float64).numpy()
        inv = 1.0 / depth.detach().to("cpu", torch.float64).numpy()
        lo, hi = inv.min(), inv.max()
        span = max(hi - lo, 1e-9 * max(abs(hi), 1.0))
        # nearest (largest inverse depth) -> -0.99, farthest -> +0.99: affine in 1/depth
        z = 0.99 - 1.98 * (inv - lo) / span
        verts = np.concatenate([uv_np, z[..., None]], axis=-1).astype("f4")  # (B, V, 3)
        faces_np = faces.detach().to("cpu").numpy().astype(np.int64)

        per_row = max(1, _MAX_FBO // w)
        per_col = max(1, _MAX_FBO // h)
        per_pass = per_row * per_col
        out = np.empty((b, h, w), dtype=np.int64)
        # make this context current for the block: other moderngl contexts in the process (the data
        # renderer, a user's) would otherwise receive these calls
        with self._lock, self.ctx:
            for s in range(0, b, per_pass):
                chunk = verts[s : s + per_pass]
                nb = chunk.shape[0]
                cols = min(nb, per_row)
                rows = math.ceil(nb / cols)
                fb = (cols * w, rows * h)
                fbo = self._framebuffer(fb)
                vbo = self.ctx.buffer(chunk.tobytes())
                idx = (faces_np[None, :, :] + (np.arange(nb) * v)[:, None, None]).astype("i4")
                ibo = self.ctx.buffer(idx.tobytes())
                vao = self.ctx.vertex_array(self.prog, [(vbo, "3f", "in_pos")], index_buffer=ibo, index_element_size=4)
                try:
                    fbo.use()
                    self.ctx.enable(self._mgl.DEPTH_TEST)
                    for i in range(4):
                        self.ctx.enable_direct(_GL_CLIP_DISTANCE0 + i)
                    self.ctx.depth_func = "<"
                    fbo.viewport = (0, 0, *fb)
                    fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
                    self.prog["tile_size"].value = (float(w), float(h))
                    self.prog["fb_size"].value = (float(fb[0]), float(fb[1]))
                    self.prog["n_verts"].value = v
                    self.prog["cols"].value = cols
                    vao.render(self._mgl.TRIANGLES)
                    raw = np.frombuffer(fbo.read(components=1, dtype="i4", attachment=0), dtype=np.int32)
                finally:
                    vao.release()
                    ibo.release()
                    vbo.release()
                img = raw.reshape(rows * h, cols * w)
                tiles = img.reshape(rows, h, cols, w).transpose(0, 2, 1, 3).reshape(rows * cols, h, w)
                prim = tiles[:nb].astype(np.int64) - 1  # b * F + f, or -1
                out[s : s + nb] = np.where(prim >= 0, prim % f, -1)
        return torch.from_numpy(out).to(dev)
