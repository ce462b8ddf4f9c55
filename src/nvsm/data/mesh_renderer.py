"""Headless textured rendering of vehicle meshes for ``nvsm data synth`` (moderngl on EGL): a camera that
reproduces PASCAL3D+'s projection exactly (:func:`gl_projection`), Lambert shading with an optional
metallic-like highlight, supersampled and box-filtered, premultiplied RGBA out.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from PIL import Image

from nvsm.data import assets as A
from nvsm.render.raster_gl import preload_triton

_VS = """
#version 330
uniform mat4 mvp;
uniform mat4 view;
in vec3 in_position;
in vec2 in_uv;
out vec2 uv;
out vec3 cam_position;
void main() {
    uv = in_uv;
    cam_position = (view * vec4(in_position, 1.0)).xyz;
    gl_Position = mvp * vec4(in_position, 1.0);
}
"""


_FS = """
#version 330
uniform sampler2D atlas;
uniform vec3 light_dir;
uniform float ambient;
uniform float intensity;
uniform float specular;
uniform float shininess;
in vec2 uv;
in vec3 cam_position;
out vec4 colour;
void main() {
    vec4 albedo = texture(atlas, uv);
    if (albedo.a < 0.5) discard;
    vec3 normal = normalize(cross(dFdx(cam_position), dFdy(cam_position)));
    float lambert = abs(dot(normal, normalize(light_dir)));
    vec3 c = albedo.rgb * min(1.0, intensity * (ambient + (1.0 - ambient) * lambert));
    if (specular > 0.0) {  // metallic-like Blinn-Phong highlight (off: the matte shading as before)
        vec3 v = normalize(-cam_position);
        vec3 hv = normalize(normalize(light_dir) + v);
        c = min(c + specular * intensity * pow(abs(dot(normal, hv)), shininess), vec3(1.0));
    }
    colour = vec4(c, 1.0);
}
"""


def _rot_x(p: float) -> np.ndarray:
    c, s = math.cos(p), math.sin(p)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _rot_z(p: float) -> np.ndarray:
    c, s = math.cos(p), math.sin(p)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def gl_projection(
    focal: float, width: int, height: int, px: float, py: float, near: float = 0.1, far: float = 100.0
) -> np.ndarray:
    """OpenGL clip matrix reproducing ``u = px + f X/(-Z)``, ``v = py - f Y/(-Z)`` (rows read top-down)."""
    return np.array(
        [
            [2 * focal / width, 0, 1 - 2 * px / width, 0],
            [0, 2 * focal / height, 2 * py / height - 1, 0],
            [0, 0, -(far + near) / (far - near), -2 * far * near / (far - near)],
            [0, 0, -1, 0],
        ]
    )


class MeshRenderer:
    """Textured, lit rendering of :class:`~nvsm.data.assets.TexturedMesh` objects (moderngl, EGL).

    ``render`` returns an RGBA image whose alpha is the object's coverage (antialiased by
    supersampling), with the PASCAL3D+ camera of :mod:`nvsm.geometry`.
    """

    def __init__(self, size: tuple[int, int], supersample: int = 2) -> None:
        preload_triton()
        import moderngl  # optional (the GL renderer); imported on use so that the CPU paths never load it

        self.size = size
        self.ss = int(supersample)
        h, w = size
        self.ctx = moderngl.create_standalone_context(backend="egl")
        self.prog = self.ctx.program(vertex_shader=_VS, fragment_shader=_FS)
        self.fbo = self.ctx.framebuffer(
            color_attachments=[self.ctx.renderbuffer((w * self.ss, h * self.ss), 4)],
            depth_attachment=self.ctx.depth_renderbuffer((w * self.ss, h * self.ss)),
        )
        self._cache: dict[int, Any] = {}
        self._retextured: set[int] = set()  # cache keys whose GL texture holds a per-image atlas
        self._mgl = moderngl

    def _upload(self, mesh: A.TexturedMesh):
        key = id(mesh)
        if key not in self._cache:
            data = np.concatenate([mesh.vertices, mesh.uv], axis=1).astype("f4")
            vbo = self.ctx.buffer(data.tobytes())
            ibo = self.ctx.buffer(mesh.faces.astype("i4").tobytes())
            vao = self.ctx.vertex_array(self.prog, [(vbo, "3f 2f", "in_position", "in_uv")], index_buffer=ibo)
            img = mesh.texture.convert("RGBA").transpose(Image.Transpose.FLIP_TOP_BOTTOM)
            tex = self.ctx.texture(img.size, 4, img.tobytes())
            tex.build_mipmaps()
            self._cache[key] = (vao, tex, mesh)  # keep the mesh alive so id() stays unique
        return self._cache[key]

    def render(
        self,
        mesh: A.TexturedMesh,
        pose: Sequence[float],
        focal: float,
        principal: Sequence[float],
        light_dir: Sequence[float] = (-0.3, 0.5, 1.0),
        ambient: float = 0.35,
        intensity: float = 1.0,
        specular: float = 0.0,
        shininess: float = 32.0,
        stretch: Sequence[float] | None = None,
        texture: Image.Image | None = None,
    ) -> np.ndarray:
        """``(H, W, 4)`` uint8 RGBA; ``pose = (azimuth, elevation, theta, distance)`` in radians;
        ``focal`` and ``principal = (u, v)`` in output pixels; ``stretch``: per-axis factors of the
        object frame; ``texture``: an atlas of the mesh's texture size used for this render only."""
        a, e, t, d = (float(x) for x in pose)
        rot = _rot_z(t) @ _rot_x(e - math.pi / 2) @ _rot_z(-a)
        centre = d * np.array([math.cos(e) * math.sin(a), -math.cos(e) * math.cos(a), math.sin(e)])
        view = np.eye(4)
        view[:3, :3], view[:3, 3] = rot, -rot @ centre
        if stretch is not None:
            view[:3, :3] = rot @ np.diag(np.asarray(stretch, dtype=np.float64))
        h, w = self.size
        ss = self.ss
        proj = gl_projection(focal * ss, w * ss, h * ss, principal[0] * ss, principal[1] * ss)
        with self.ctx:  # this context must be current (other moderngl contexts may exist)
            return self._draw(mesh, proj, view, light_dir, ambient, intensity, specular, shininess, texture)

    def _draw(self, mesh, proj, view, light_dir, ambient, intensity, specular, shininess, texture) -> np.ndarray:
        h, w = self.size
        ss = self.ss
        vao, tex, _ = self._upload(mesh)
        if texture is not None or id(mesh) in self._retextured:
            img = (texture or mesh.texture).convert("RGBA").transpose(Image.Transpose.FLIP_TOP_BOTTOM)
            tex.write(img.tobytes())
            tex.build_mipmaps()
            (self._retextured.add if texture is not None else self._retextured.discard)(id(mesh))
        self.fbo.use()
        self.ctx.enable(self._mgl.DEPTH_TEST)
        self.ctx.disable(self._mgl.CULL_FACE)
        self.fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        tex.use(0)
        self.prog["atlas"].value = 0
        self.prog["mvp"].write((proj @ view).T.astype("f4").tobytes())
        self.prog["view"].write(view.T.astype("f4").tobytes())
        self.prog["light_dir"].value = tuple(float(x) for x in light_dir)
        self.prog["ambient"].value = float(ambient)
        self.prog["intensity"].value = float(intensity)
        self.prog["specular"].value = float(specular)
        self.prog["shininess"].value = float(shininess)
        vao.render(self._mgl.TRIANGLES)
        px = np.frombuffer(self.fbo.read(components=4), dtype=np.uint8).reshape(h * ss, w * ss, 4)[::-1]
        if ss > 1:  # box-filter down: premultiplied colour (background is transparent black)
            px = px.reshape(h, ss, w, ss, 4).astype(np.float32).mean((1, 3))
            return np.clip(np.rint(px), 0, 255).astype(np.uint8)
        return np.ascontiguousarray(px)
