"""The differentiable feature rasteriser.

A renderer is a rasteriser (which face is visible per pixel: a backend) plus a shader (barycentric
interpolation of per-vertex features, in PyTorch and differentiable), as in PyTorch3D::

    from nvsm.render import render_features
    out = render_features(mesh.vertices, mesh.faces, features, poses, camera, backend="auto")
    out.features   # (B, H, W, D), zero on the background
    out.mask       # (B, H, W) bool coverage
    out.face_idx   # (B, H, W) visible face, -1 on the background

Backends (:func:`get_rasterizer`):

* ``"torch"``: pure PyTorch on any device, the reference (:mod:`nvsm.render.raster_torch`);
* ``"gl"``: OpenGL via moderngl on headless EGL, the fast CPU path (:mod:`nvsm.render.raster_gl`);
* ``"auto"``: ``gl`` for CPU tensors when an EGL context can be made, else ``torch``.

When ``gl`` is asked for but unavailable, a warning is logged once and ``torch`` is used. ``gl``
draws CPU tensors only: asked for with tensors on another device (CUDA), the ``torch`` backend
rasterises them on that device instead (a warning, once), so nothing is copied to the CPU.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import torch

from nvsm.checks import check_shape
from nvsm.configs.pose import BACKENDS
from nvsm.geometry import Camera, check_poses, project_points
from nvsm.render.base import Fragments, Rasterizer, barycentrics, interpolate_features
from nvsm.render.raster_torch import TorchRasterizer

log = logging.getLogger(__name__)

_GL_INSTANCE = None
_GL_FAILED: str | None = None
_GL_OFF_CPU_WARNED = False


def gl_available() -> bool:
    """Whether the ``gl`` backend can be used on this machine (creates the context once)."""
    return _gl() is not None


def gl_error() -> str | None:
    """Why the ``gl`` backend cannot be used here (``None`` if it can); tries to create the context
    first, so the answer is never from before the first attempt."""
    _gl()
    return _GL_FAILED


def _gl():
    global _GL_INSTANCE, _GL_FAILED
    if _GL_INSTANCE is None and _GL_FAILED is None:
        try:
            from nvsm.render.raster_gl import GLRasterizer

            _GL_INSTANCE = GLRasterizer()
        except Exception as exc:  # GLUnavailable or an import failure
            _GL_FAILED = str(exc)
            log.warning("gl rasteriser unavailable (%s); falling back to the torch backend", exc)
    return _GL_INSTANCE


def get_rasterizer(backend: str = "auto", device: torch.device | str | None = None) -> Rasterizer:
    """The rasteriser for a backend name.

    Args:
        backend: ``"auto"``, ``"torch"`` or ``"gl"``.
        device: the device of the tensors to rasterise (``None``: the CPU); off the CPU, ``"auto"``
            and ``"gl"`` give ``torch`` (``gl`` with a warning, once).

    Raises:
        ValueError: an unknown backend name.
    """
    global _GL_OFF_CPU_WARNED
    if backend not in BACKENDS:
        raise ValueError(f"backend: unknown {backend!r}; choose one of {BACKENDS}")
    dev = torch.device(device) if device is not None else torch.device("cpu")
    if backend == "gl" and dev.type != "cpu" and not _GL_OFF_CPU_WARNED:
        _GL_OFF_CPU_WARNED = True
        log.warning("backend: 'gl' draws CPU tensors only; rasterising the %s tensors with 'torch' there", dev.type)
    if backend == "torch" or dev.type != "cpu":
        return TorchRasterizer()
    gl = _gl()
    return gl if gl is not None else TorchRasterizer()


@dataclass
class RenderOutput:
    """What :func:`render_features` returns.

    Attributes:
        features: ``(B, H, W, D)`` rendered feature map (zero on the background).
        mask: ``(B, H, W)`` bool coverage.
        face_idx: ``(B, H, W)`` visible face per pixel, ``-1`` on the background.
        fragments: the :class:`~nvsm.render.base.Fragments` (barycentrics, depth).
        uv: ``(B, V, 2)`` projected vertices; ``depth``: ``(B, V)``.
    """

    features: torch.Tensor
    mask: torch.Tensor
    face_idx: torch.Tensor
    fragments: Fragments
    uv: torch.Tensor
    depth: torch.Tensor


def rasterize(
    vertices: torch.Tensor,
    faces: torch.Tensor,
    poses: torch.Tensor,
    camera: Camera,
    backend: str | Rasterizer = "auto",
    perspective_correct: bool = True,
) -> tuple[Fragments, torch.Tensor, torch.Tensor]:
    """Project and rasterise a mesh for a batch of poses.

    Args:
        vertices: ``(V, 3)`` object-frame vertices.
        faces: ``(F, 3)`` int64.
        poses: ``(B, 4)`` (azimuth, elevation, theta, distance), radians.
        camera: the camera; its ``image_size`` is the output size.
        backend: a name or a rasteriser instance.
        perspective_correct: 3D-correct (default) or screen-space barycentrics.

    Returns:
        ``(fragments, uv, depth)``.

    Raises:
        ValueError: a mesh without faces, NaN poses, an object behind the camera, bad shapes.
    """
    check_shape(vertices, ["V", 3], "vertices")
    f = check_shape(faces, ["F", 3], "faces")["F"]
    if f == 0:
        raise ValueError("faces: the mesh has no faces")
    check_poses(poses)
    uv, depth = project_points(vertices, poses, camera)
    rast = get_rasterizer(backend, uv.device) if isinstance(backend, str) else backend
    face_idx = rast.face_index(uv, depth, faces, camera.image_size)
    frags = barycentrics(uv, depth, faces, face_idx, perspective_correct=perspective_correct)
    return frags, uv, depth


def render_features(
    vertices: torch.Tensor,
    faces: torch.Tensor,
    features: torch.Tensor,
    poses: torch.Tensor,
    camera: Camera,
    backend: str | Rasterizer = "auto",
    perspective_correct: bool = True,
) -> RenderOutput:
    """Render per-vertex features into feature maps (paper eq. 2), differentiably.

    Args:
        vertices: ``(V, 3)`` object-frame vertices (e.g. ``CuboidMesh.vertices``).
        faces: ``(F, 3)`` int64.
        features: ``(V, D)`` vertex features shared by the batch, or ``(B, V, D)``.
        poses: ``(B, 4)`` poses, radians (see :mod:`nvsm.geometry`).
        camera: the camera (on a stride-s feature grid use ``camera.for_stride(s)``).
        backend: ``"auto"``, ``"torch"``, ``"gl"`` or a rasteriser instance.
        perspective_correct: 3D-correct (default) or screen-space barycentrics.

    Returns:
        :class:`RenderOutput`; ``features`` is differentiable w.r.t. ``poses``, ``vertices`` and
        ``features`` (not through silhouette changes).

    Raises:
        ValueError: a feature tensor whose vertex count differs from the mesh's, plus the errors of
            :func:`rasterize`.
    """
    v = check_shape(vertices, ["V", 3], "vertices")["V"]
    if features.dim() == 2:
        if features.shape[0] != v:
            raise ValueError(f"features: expected {v} rows (one per vertex), got shape {tuple(features.shape)}")
    elif features.dim() == 3:
        if features.shape[1] != v or features.shape[0] != poses.shape[0]:
            raise ValueError(f"features: expected (B={poses.shape[0]}, V={v}, D), got shape {tuple(features.shape)}")
    else:
        raise ValueError(f"features: expected (V, D) or (B, V, D), got shape {tuple(features.shape)}")
    frags, uv, depth = rasterize(vertices, faces, poses, camera, backend, perspective_correct)
    feats = interpolate_features(frags, faces, features)
    return RenderOutput(features=feats, mask=frags.mask, face_idx=frags.face_idx, fragments=frags, uv=uv, depth=depth)


class FeatureRenderer(torch.nn.Module):
    """A mesh and a rasteriser backend bundled: ``renderer(features, poses, camera) -> RenderOutput``."""

    def __init__(
        self, vertices: torch.Tensor, faces: torch.Tensor, backend: str = "auto", perspective_correct: bool = True
    ):
        super().__init__()
        self.register_buffer("vertices", vertices.float())
        self.register_buffer("faces", faces.long())
        self.backend = backend
        self.perspective_correct = perspective_correct

    def forward(self, features: torch.Tensor, poses: torch.Tensor, camera: Camera) -> RenderOutput:
        return render_features(
            self.vertices.to(poses.dtype), self.faces, features, poses, camera, self.backend, self.perspective_correct
        )


__all__ = [
    "BACKENDS",
    "FeatureRenderer",
    "Fragments",
    "RenderOutput",
    "barycentrics",
    "get_rasterizer",
    "gl_available",
    "gl_error",
    "interpolate_features",
    "rasterize",
    "render_features",
]
