"""A photo's camera frame and a crop's virtual camera: the rotation between them and poses across it.

A crop centred on an object is seen by a virtual camera that shares the photo camera's centre and
looks along the ray through the object centre (:mod:`nvsm.geometry`, "Photos and their camera frame").
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from nvsm.geometry.camera import Camera
from nvsm.geometry.poses import pose_to_rotation, rotation_to_angles

CV_FROM_PASCAL_CAMERA = np.diag([1.0, -1.0, -1.0])
"""PASCAL3D+ camera axes (``y`` up, looking along ``-z``) -> OpenCV/KITTI camera axes (``y`` down,
``z`` forward): ``X_cv = CV_FROM_PASCAL_CAMERA @ X_pascal`` (a rotation by pi about ``x``)."""


def ray_rotation(ray: torch.Tensor | np.ndarray | Sequence[float]) -> torch.Tensor:
    """The smallest rotation ``W`` with ``W ray / |ray| = (0, 0, -1)``: from a camera to the virtual
    camera at the same centre that looks along ``ray`` (PASCAL3D+ camera axes, so a ray in front of the
    camera has ``z < 0``).

    Args:
        ray: ``(..., 3)`` directions in the camera frame (any length; float64 is used).

    Returns:
        ``(..., 3, 3)`` float64 rotations (Rodrigues: ``I + [v]x + [v]x^2 / (1 + c)``, ``v = r x (-z)``,
        ``c = r . (-z)``).

    Raises:
        ValueError: a zero or non-finite ray, or one pointing straight backwards (along ``+z``,
            where no smallest rotation is unique).
    """
    r = torch.as_tensor(np.asarray(ray, dtype=np.float64) if not torch.is_tensor(ray) else ray, dtype=torch.float64)
    if r.shape[-1] != 3:
        raise ValueError(f"ray: expected shape (..., 3), got {tuple(r.shape)}")
    n = r.norm(dim=-1, keepdim=True)
    if not torch.isfinite(r).all() or (n == 0).any():
        raise ValueError("ray: must be finite and non-zero")
    r = r / n
    c = -r[..., 2]
    if (c <= -1 + 1e-9).any():
        raise ValueError("ray: points straight backwards (+z); no unique smallest rotation")
    v = torch.stack([-r[..., 1], r[..., 0], torch.zeros_like(c)], dim=-1)  # r x (0, 0, -1)
    z = torch.zeros_like(c)
    vx = torch.stack([z, -v[..., 2], v[..., 1], v[..., 2], z, -v[..., 0], -v[..., 1], v[..., 0], z], -1)
    vx = vx.reshape(*c.shape, 3, 3)
    eye = torch.eye(3, dtype=torch.float64).expand_as(vx)
    return eye + vx + vx @ vx / (1.0 + c)[..., None, None]


def pixel_ray(uv: torch.Tensor | Sequence[float], camera: Camera) -> torch.Tensor:
    """The ray ``((u - px) / f, -(v - py) / f, -1)`` through pixel coordinates ``uv (..., 2)`` of a
    camera, in PASCAL3D+ camera axes; ``(..., 3)`` float64 (not normalised)."""
    uv = torch.as_tensor(uv, dtype=torch.float64)
    f = torch.as_tensor(camera.focal, dtype=torch.float64)
    p = torch.as_tensor(camera.principal, dtype=torch.float64)
    x = (uv[..., 0] - p[..., 0]) / f
    y = -(uv[..., 1] - p[..., 1]) / f
    return torch.stack([x, y, -torch.ones_like(x)], dim=-1)


def viewpoint_to_camera_rotation(angles: torch.Tensor, ray: torch.Tensor | Sequence[float]) -> torch.Tensor:
    """The object's rotation in a camera's frame from its viewpoint relative to a ray.

    ``R_cam = W^T camera_rotation(a, e, t)`` with ``W = ray_rotation(ray)`` (:mod:`nvsm.geometry`).

    Args:
        angles: ``(..., 3+)`` (azimuth, elevation, theta[, distance]) radians, as seen by the virtual
            camera looking along ``ray``.
        ray: ``(..., 3)`` the ray through the object centre, PASCAL3D+ camera axes.

    Returns:
        ``(..., 3, 3)`` float64 object-to-camera rotation, PASCAL3D+ camera axes (``x`` right, ``y``
        up, looking along ``-z``); ``CV_FROM_PASCAL_CAMERA @ R_cam`` for OpenCV's axes.
    """
    a = torch.as_tensor(angles, dtype=torch.float64)
    return ray_rotation(ray).transpose(-1, -2) @ pose_to_rotation(a)


def camera_rotation_to_viewpoint(
    rotation: torch.Tensor | np.ndarray, ray: torch.Tensor | Sequence[float]
) -> tuple[torch.Tensor, torch.Tensor]:
    """Inverse of :func:`viewpoint_to_camera_rotation`.

    Args:
        rotation: ``(..., 3, 3)`` object-to-camera rotation (PASCAL3D+ object and camera axes).
        ray: ``(..., 3)`` the ray through the object centre.

    Returns:
        ``(angles (..., 3), R_virtual (..., 3, 3))``: (azimuth, elevation, theta) radians
        (:func:`rotation_to_angles` ranges) and the object-to-virtual-camera rotation ``W R``, float64.
    """
    rot = torch.as_tensor(np.asarray(rotation) if not torch.is_tensor(rotation) else rotation, dtype=torch.float64)
    rv = ray_rotation(ray) @ rot
    return rotation_to_angles(rv), rv
