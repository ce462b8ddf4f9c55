r"""Pose geometry: PASCAL3D+ viewpoints, cameras, projection, crop normalisation and pose metrics.

All conventions of the package are written down here, once.

**World (object) frame.** PASCAL3D+'s CAD frame: ``z`` up, the object's front facing ``-y``
(a camera at azimuth 0 sits on the ``-y`` axis and sees the front), ``x`` the lateral axis.

**Pose.** A pose is a tensor ``(..., 4)`` with columns ``(azimuth, elevation, theta, distance)``
(:data:`POSE_FIELDS`), angles in **radians**:

* azimuth ``a``: rotation of the camera about the world ``+z`` axis; ``a = 0`` puts the camera on
  ``-y``; range ``[0, 2*pi)``.
* elevation ``e``: ``e > 0`` puts the camera above the object.
* theta ``t``: in-plane rotation, counter-clockwise on screen.
* distance ``d``: distance of the camera centre from the world origin (the camera always looks at
  the origin, as in PASCAL3D+).

**Camera centre and rotation** (PASCAL3D+'s ``project_3d.m``)::

    C = d * (cos e * sin a, -cos e * cos a, sin e)
    R = Rz(t) @ Rx(e - pi/2) @ Rz(-a)          (world -> camera)
    X_cam = R @ (X - C)

The camera looks along ``-z_cam``, with ``x_cam`` to the right and ``y_cam`` up; the depth of a
point is ``-Z_cam`` (positive in front of the camera).

**Pixels.** ``uv = (u, v) = (column, row)``, continuous coordinates in which pixel ``(row, col)``
covers ``[col, col + 1) x [row, row + 1)``; its centre is ``(col + 0.5, row + 0.5)``. A
:class:`Camera` holds the focal length in pixels (PASCAL3D+'s ``focal * viewport``), the principal
point ``(px, py)`` and the image size ``(H, W)``::

    u = px + f * X_cam / (-Z_cam)
    v = py - f * Y_cam / (-Z_cam)

This is exactly PASCAL3D+'s projection (which applies the in-plane rotation after the perspective
division; the two orders agree because ``Rz`` does not change depth).

**Feature grids.** A feature map of stride ``s`` has cell ``(i, j)`` covering image pixels
``[s*j, s*(j+1)) x [s*i, s*(i+1))``: grid coordinates are image coordinates divided by ``s``
(:meth:`Camera.for_stride`), and the cell holding a point is ``floor(uv / s)``.

**Crop normalisation** (NeMo): every training or test crop is rescaled so that the object looks as
if it were at distance 5 seen with focal 3000 px, and centred on the principal point (the projection
of the object origin) -- see :func:`normalise_crop`.

**Photos and their camera frame.** A crop is centred on the object: its camera is a *virtual*
camera that shares the photo camera's centre and is turned by the smallest rotation ``W`` taking the
ray through the object centre onto the optical axis. A pose (azimuth, elevation, theta) read from a
crop is therefore the PASCAL3D+ viewpoint **relative to that ray**; the object's rotation in the
photo's own camera frame (PASCAL3D+ camera axes: ``x`` right, ``y`` up, looking along ``-z``) is
``R_cam = W^T camera_rotation(a, e, t)`` -- :func:`viewpoint_to_camera_rotation` and its inverse
:func:`camera_rotation_to_viewpoint` (used by the KITTI converter and by :mod:`nvsm.api`). OpenCV's
and KITTI's camera axes (``y`` down, ``z`` forward) are ``CV_FROM_PASCAL_CAMERA @`` these.

**Rotation error**: ``Delta(R1, R2) = ||logm(R1^T R2)||_F / sqrt(2)``, the geodesic angle, computed
as ``arccos((tr(R1^T R2) - 1) / 2)`` through ``atan2`` (exact near 0 and pi) -- see
:func:`rotation_error`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from nvsm.checks import check_finite, check_shape

POSE_FIELDS = ("azimuth", "elevation", "theta", "distance")
"""Column order of pose tensors."""

CANONICAL_DISTANCE = 5.0
"""Distance of every object after crop normalisation (NeMo)."""

CANONICAL_FOCAL = 3000.0
"""Focal length (pixels) of every crop after normalisation (NeMo)."""

CV_FROM_PASCAL_CAMERA = np.diag([1.0, -1.0, -1.0])
"""PASCAL3D+ camera axes (``y`` up, looking along ``-z``) -> OpenCV/KITTI camera axes (``y`` down,
``z`` forward): ``X_cv = CV_FROM_PASCAL_CAMERA @ X_pascal`` (a rotation by pi about ``x``)."""

MIN_DEPTH = 1e-4
"""Points closer to the camera plane than this (in world units) count as behind the camera."""


# --------------------------------------------------------------------------------------------
# Poses and rotations
# --------------------------------------------------------------------------------------------


def make_poses(
    azimuth: torch.Tensor | float | Sequence[float],
    elevation: torch.Tensor | float | Sequence[float] = 0.0,
    theta: torch.Tensor | float | Sequence[float] = 0.0,
    distance: torch.Tensor | float | Sequence[float] = CANONICAL_DISTANCE,
    *,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Stack pose parameters (radians) into a ``(B, 4)`` pose tensor, broadcasting scalars.

    Args:
        azimuth, elevation, theta: angles in radians, scalars or ``(B,)``.
        distance: camera distance, scalar or ``(B,)``.

    Returns:
        ``(B, 4)`` tensor with columns :data:`POSE_FIELDS`.
    """
    parts = [torch.as_tensor(x, dtype=dtype, device=device).reshape(-1) for x in (azimuth, elevation, theta, distance)]
    b = max(p.numel() for p in parts)
    out = []
    for name, p in zip(POSE_FIELDS, parts):
        if p.numel() not in (1, b):
            raise ValueError(f"{name}: expected 1 or {b} values, got {p.numel()}")
        out.append(p.expand(b))
    return torch.stack(out, dim=-1)


def check_poses(poses: torch.Tensor, name: str = "poses") -> int:
    """Validate a ``(B, 4)`` pose tensor; return ``B``.

    Raises:
        ValueError: wrong shape, NaN/inf, or a non-positive distance.
    """
    b = check_shape(poses, ["B", 4], name)["B"]
    check_finite(poses, name)
    if (poses[:, 3] <= 0).any():
        raise ValueError(f"{name}: distance (column 3) must be positive, got min {poses[:, 3].min().item():.4g}")
    return b


def rot_x(phi: torch.Tensor) -> torch.Tensor:
    """Rotation matrices about ``x``: ``(...,)`` angles -> ``(..., 3, 3)``."""
    c, s = torch.cos(phi), torch.sin(phi)
    o, z = torch.ones_like(phi), torch.zeros_like(phi)
    return torch.stack([o, z, z, z, c, -s, z, s, c], dim=-1).reshape(*phi.shape, 3, 3)


def rot_z(phi: torch.Tensor) -> torch.Tensor:
    """Rotation matrices about ``z``: ``(...,)`` angles -> ``(..., 3, 3)``."""
    c, s = torch.cos(phi), torch.sin(phi)
    o, z = torch.ones_like(phi), torch.zeros_like(phi)
    return torch.stack([c, -s, z, s, c, z, z, z, o], dim=-1).reshape(*phi.shape, 3, 3)


def camera_rotation(azimuth: torch.Tensor, elevation: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
    """World-to-camera rotation ``R = Rz(theta) @ Rx(elevation - pi/2) @ Rz(-azimuth)``.

    Args:
        azimuth, elevation, theta: ``(...,)`` radians (broadcast together).

    Returns:
        ``(..., 3, 3)`` rotation matrices. This is also the rotation used by the pose error metric.
    """
    azimuth, elevation, theta = torch.broadcast_tensors(
        torch.as_tensor(azimuth), torch.as_tensor(elevation), torch.as_tensor(theta)
    )
    return rot_z(theta) @ rot_x(elevation - math.pi / 2) @ rot_z(-azimuth)


def camera_center(azimuth: torch.Tensor, elevation: torch.Tensor, distance: torch.Tensor) -> torch.Tensor:
    """Camera centre ``C = d (cos e sin a, -cos e cos a, sin e)`` in the world frame, ``(..., 3)``."""
    azimuth, elevation, distance = torch.broadcast_tensors(
        torch.as_tensor(azimuth), torch.as_tensor(elevation), torch.as_tensor(distance)
    )
    ce = torch.cos(elevation)
    return distance[..., None] * torch.stack(
        [ce * torch.sin(azimuth), -ce * torch.cos(azimuth), torch.sin(elevation)], dim=-1
    )


def pose_to_rotation(poses: torch.Tensor) -> torch.Tensor:
    """``(..., 4)`` poses (or ``(..., 3)`` angles) -> ``(..., 3, 3)`` world-to-camera rotations."""
    return camera_rotation(poses[..., 0], poses[..., 1], poses[..., 2])


def pose_to_extrinsics(poses: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """World-to-camera extrinsics ``X_cam = R @ X + t`` of ``(B, 4)`` poses.

    Returns:
        ``R`` of shape ``(B, 3, 3)`` and ``t = -R @ C`` of shape ``(B, 3)``.
    """
    rot = pose_to_rotation(poses)
    c = camera_center(poses[..., 0], poses[..., 1], poses[..., 3])
    t = -(rot @ c[..., None])[..., 0]
    return rot, t


def rotation_to_angles(rot: torch.Tensor) -> torch.Tensor:
    """Invert :func:`camera_rotation`: ``(..., 3, 3)`` -> ``(..., 3)`` (azimuth, elevation, theta).

    Azimuth is wrapped to ``[0, 2*pi)``, theta to ``(-pi, pi]``, elevation lies in ``[-pi/2, pi/2]``.
    At the poles (``|elevation| = pi/2``) azimuth and theta are not separable; theta is then 0.
    """
    r = rot
    # third row is C / d = (cos e sin a, -cos e cos a, sin e)
    elev = torch.asin(r[..., 2, 2].clamp(-1.0, 1.0))
    azim = torch.atan2(r[..., 2, 0], -r[..., 2, 1]) % (2 * math.pi)
    # third column is (-sin t cos e, cos t cos e, sin e)
    theta = torch.atan2(-r[..., 0, 2], r[..., 1, 2])
    pole = torch.cos(elev).abs() < 1e-6
    if pole.any():
        # R = Rz(t) Rx(+-pi/2 - pi/2) Rz(-a): only t -+ a is defined; put it all in azimuth
        # (with t = 0 the first row of R is (cos a, sin a, 0) at both poles).
        azim_p = torch.atan2(r[..., 0, 1], r[..., 0, 0]) % (2 * math.pi)
        azim = torch.where(pole, azim_p, azim)
        theta = torch.where(pole, torch.zeros_like(theta), theta)
    return torch.stack([azim, elev, theta], dim=-1)


def camera_center_to_angles(center: torch.Tensor) -> torch.Tensor:
    """Camera centre ``(..., 3)`` -> ``(..., 3)`` (azimuth in ``[0, 2*pi)``, elevation, distance)."""
    d = center.norm(dim=-1)
    azim = torch.atan2(center[..., 0], -center[..., 1]) % (2 * math.pi)
    elev = torch.asin((center[..., 2] / d.clamp_min(1e-12)).clamp(-1.0, 1.0))
    return torch.stack([azim, elev, d], dim=-1)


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

    ``R_cam = W^T camera_rotation(a, e, t)`` with ``W = ray_rotation(ray)`` (module docstring).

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


def wrap_angle(x: torch.Tensor) -> torch.Tensor:
    """Wrap angles to ``(-pi, pi]``."""
    return torch.remainder(x + math.pi, 2 * math.pi) - math.pi


def flip_poses(poses: torch.Tensor) -> torch.Tensor:
    """Pose of the horizontally mirrored image of an ``x``-symmetric object: ``(2*pi - a, e, -theta, d)``.

    The principal point mirrors too (:func:`flip_principal`); crops are centred on it, so it stays put.
    """
    out = poses.clone()
    out[..., 0] = torch.remainder(2 * math.pi - poses[..., 0], 2 * math.pi)
    out[..., 2] = -poses[..., 2]
    return out


def flip_principal(principal: torch.Tensor, width: float) -> torch.Tensor:
    """Mirror principal points ``(..., 2)`` = ``(u, v)`` in an image of the given width: ``u -> W - u``."""
    out = principal.clone()
    out[..., 0] = width - principal[..., 0]
    return out


# --------------------------------------------------------------------------------------------
# Camera and projection
# --------------------------------------------------------------------------------------------


@dataclass
class Camera:
    """A pinhole camera looking at the world origin.

    Attributes:
        focal: focal length in pixels (PASCAL3D+'s ``focal * viewport``), float or ``(B,)`` tensor.
        principal: principal point ``(u, v) = (px, py)`` in pixels, ``(2,)`` or ``(B, 2)``.
            ``None`` puts it at the image centre ``(W/2, H/2)``.
        image_size: ``(H, W)`` in pixels.
    """

    focal: float | torch.Tensor
    image_size: tuple[int, int]
    principal: torch.Tensor | Sequence[float] | None = None

    def __post_init__(self) -> None:
        h, w = self.image_size
        if int(h) <= 0 or int(w) <= 0:
            raise ValueError(f"image_size: must be positive (H, W), got {self.image_size}")
        self.image_size = (int(h), int(w))
        if self.principal is None:
            self.principal = torch.tensor([w / 2.0, h / 2.0])  # cpu: moved by Camera.to / project_points
        self.principal = torch.as_tensor(self.principal, dtype=torch.float64)
        if self.principal.shape[-1] != 2 or self.principal.dim() > 2:
            raise ValueError(f"principal: expected shape (2,) or (B, 2), got {tuple(self.principal.shape)}")
        f = torch.as_tensor(self.focal)  # cpu: only checked here (a float focal)
        if not torch.isfinite(f).all() or (f <= 0).any():
            raise ValueError(f"focal: must be positive and finite, got {self.focal}")

    def to(self, device: torch.device | str) -> Camera:
        """The same camera with its principal point (and a per-pose focal tensor) on ``device``."""
        focal = self.focal.to(device) if isinstance(self.focal, torch.Tensor) else self.focal
        return Camera(focal, self.image_size, self.principal.to(device))

    @property
    def height(self) -> int:
        return self.image_size[0]

    @property
    def width(self) -> int:
        return self.image_size[1]

    def scaled(self, factor: float, image_size: tuple[int, int] | None = None) -> Camera:
        """The same camera for an image resized by ``factor`` (focal and principal scale by it)."""
        h, w = self.image_size
        size = image_size or (max(1, round(h * factor)), max(1, round(w * factor)))
        return Camera(self.focal * factor, size, torch.as_tensor(self.principal) * factor)

    def for_stride(self, stride: int) -> Camera:
        """The camera of a stride-``stride`` feature grid of size ``(H // stride, W // stride)``."""
        h, w = self.image_size
        return self.scaled(1.0 / stride, (h // stride, w // stride))

    @staticmethod
    def canonical(image_size: tuple[int, int], scale: float = 1.0) -> Camera:
        """The camera of a NeMo-normalised crop: focal ``3000 * scale``, principal at the centre."""
        return Camera(CANONICAL_FOCAL * scale, image_size)

    def to_dict(self) -> dict:
        return {
            "focal": torch.as_tensor(self.focal).tolist(),
            "principal": torch.as_tensor(self.principal).tolist(),
            "image_size": list(self.image_size),
        }


def _batch_param(x: torch.Tensor | float, b: int, like: torch.Tensor, trailing: int, name: str) -> torch.Tensor:
    x = torch.as_tensor(x, dtype=like.dtype, device=like.device)
    if trailing == 0:
        x = x.reshape(-1)
        if x.numel() not in (1, b):
            raise ValueError(f"camera.{name}: expected 1 or {b} values, got {x.numel()}")
        return x.expand(b)
    x = x.reshape(-1, trailing)
    if x.shape[0] not in (1, b):
        raise ValueError(f"camera.{name}: expected 1 or {b} rows, got {x.shape[0]}")
    return x.expand(b, trailing)


def transform_points(points: torch.Tensor, poses: torch.Tensor) -> torch.Tensor:
    """World points to camera coordinates.

    Args:
        points: ``(N, 3)`` shared by all poses, or ``(B, N, 3)``.
        poses: ``(B, 4)``.

    Returns:
        ``(B, N, 3)`` camera coordinates ``X_cam = R (X - C)``.
    """
    b = check_poses(poses)
    if points.dim() == 2:
        check_shape(points, ["N", 3], "points")
        points = points.expand(b, -1, -1)
    else:
        check_shape(points, [b, "N", 3], "points")
    rot, t = pose_to_extrinsics(poses.to(points.dtype))
    return points @ rot.transpose(-1, -2) + t[:, None, :]


def project_points(
    points: torch.Tensor, poses: torch.Tensor, camera: Camera, *, check_depth: bool = True
) -> tuple[torch.Tensor, torch.Tensor]:
    """Perspective projection of world points to pixels (PASCAL3D+'s formula).

    Args:
        points: ``(N, 3)`` or ``(B, N, 3)`` world points.
        poses: ``(B, 4)`` poses (see the module docstring).
        camera: the camera; ``focal`` may be per pose ``(B,)``, ``principal`` ``(B, 2)``.
        check_depth: raise if a point lies at or behind the camera plane.

    Returns:
        ``uv`` ``(B, N, 2)`` pixel coordinates ``(u, v) = (column, row)`` and ``depth`` ``(B, N)``
        (``-Z_cam``, positive in front). Differentiable with respect to points and poses.

    Raises:
        ValueError: bad shapes, NaN poses, or (with ``check_depth``) a point behind the camera.
    """
    xc = transform_points(points, poses)
    b = xc.shape[0]
    depth = -xc[..., 2]
    if check_depth and (depth <= MIN_DEPTH).any():
        nb = int((depth <= MIN_DEPTH).any(dim=1).sum())
        raise ValueError(
            f"poses: the camera puts (part of) the object at or behind it for {nb} pose(s) "
            f"(min depth {depth.min().item():.4g}); increase the distance (column 3)"
        )
    f = _batch_param(camera.focal, b, xc, 0, "focal")
    p = _batch_param(camera.principal, b, xc, 2, "principal")
    inv = 1.0 / depth
    u = p[:, None, 0] + f[:, None] * xc[..., 0] * inv
    v = p[:, None, 1] - f[:, None] * xc[..., 1] * inv
    return torch.stack([u, v], dim=-1), depth


def project_camera_points(points: torch.Tensor | np.ndarray, camera: Camera) -> tuple[torch.Tensor, torch.Tensor]:
    """Perspective projection of points given in camera coordinates (PASCAL3D+ camera axes).

    Args:
        points: ``(..., 3)`` camera-frame points ``X_cam`` (e.g. ``R @ X + t`` of a pose in a photo's
            camera frame); the camera looks along ``-z``.
        camera: a camera with one focal and principal point.

    Returns:
        ``uv (..., 2)`` pixel coordinates (``u = px + f x / (-z)``, ``v = py - f y / (-z)``, as
        :func:`project_points`) and ``depth (...,)`` = ``-z`` (points at or behind the camera get
        non-finite or mirrored ``uv``: check ``depth > 0``).
    """
    xc = torch.as_tensor(np.asarray(points) if not torch.is_tensor(points) else points, dtype=torch.float64)
    f = torch.as_tensor(camera.focal, dtype=torch.float64)
    p = torch.as_tensor(camera.principal, dtype=torch.float64)
    depth = -xc[..., 2]
    u = p[..., 0] + f * xc[..., 0] / depth
    v = p[..., 1] - f * xc[..., 1] / depth
    return torch.stack([u, v], dim=-1), depth


def to_feature_grid(uv: torch.Tensor, stride: int) -> torch.Tensor:
    """Image pixel coordinates -> continuous coordinates on a stride-``stride`` feature grid."""
    return uv / stride


def feature_cells(uv: torch.Tensor, stride: int, grid_size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """The feature cell holding each image point.

    Args:
        uv: ``(..., 2)`` image pixel coordinates ``(u, v)``.
        stride: the feature map's stride.
        grid_size: ``(h, w)`` of the feature map.

    Returns:
        ``(row, col)`` long tensors ``(...,)`` = ``floor(v / stride), floor(u / stride)`` and a bool
        mask ``(...,)`` telling which cells lie inside the grid.
    """
    cells = torch.floor(uv / stride).long()
    col, row = cells[..., 0], cells[..., 1]
    inside = (row >= 0) & (row < grid_size[0]) & (col >= 0) & (col < grid_size[1])
    return torch.stack([row, col], dim=-1), inside


# --------------------------------------------------------------------------------------------
# Crop normalisation
# --------------------------------------------------------------------------------------------


def normalisation_scale(
    distance: float, focal: float, target_distance: float = CANONICAL_DISTANCE, target_focal: float = CANONICAL_FOCAL
) -> float:
    """Resize factor that makes an object at ``distance`` seen with ``focal`` px look as if it were
    at ``target_distance`` with ``target_focal`` px (NeMo: ``d / 5`` when ``focal = 3000``)."""
    if not (distance > 0 and focal > 0):
        raise ValueError(f"distance and focal must be positive, got distance={distance}, focal={focal}")
    return (target_focal / target_distance) * distance / focal


@dataclass
class CropInfo:
    """How a normalised crop relates to its source image.

    ``crop_uv = (source_uv - principal_src) * scale + (W_out / 2, H_out / 2)``.
    """

    scale: float
    principal_src: tuple[float, float]
    out_size: tuple[int, int]
    bbox: tuple[float, float, float, float] | None = None
    """Object box ``(x0, y0, x1, y1)`` in crop pixels (not clipped), if a source box was given."""

    def to_crop(self, uv: np.ndarray) -> np.ndarray:
        """Map source-image pixel coordinates ``(..., 2)`` into the crop."""
        h, w = self.out_size
        return (np.asarray(uv, dtype=np.float64) - np.asarray(self.principal_src)) * self.scale + np.array(
            [w / 2, h / 2]
        )

    def to_source(self, uv: np.ndarray) -> np.ndarray:
        """Map crop pixel coordinates ``(..., 2)`` back into the source image."""
        h, w = self.out_size
        return (np.asarray(uv, dtype=np.float64) - np.array([w / 2, h / 2])) / self.scale + np.asarray(
            self.principal_src
        )


def normalise_crop(
    image,
    principal: tuple[float, float],
    distance: float,
    focal: float,
    out_size: tuple[int, int],
    bbox: tuple[float, float, float, float] | None = None,
    *,
    out_scale: float = 1.0,
):
    """NeMo's crop normalisation, with sub-pixel exactness.

    The image is rescaled by ``r = normalisation_scale(distance, focal) * out_scale`` and cropped to
    ``out_size`` so that the principal point lands exactly on the crop centre ``(W/2, H/2)``; areas
    outside the source are zero (black). The object then appears at distance
    :data:`CANONICAL_DISTANCE` seen with focal ``CANONICAL_FOCAL * out_scale``; its angles are unchanged.

    Args:
        image: a ``PIL.Image``.
        principal: ``(px, py)`` in source pixels (the projection of the object origin).
        distance, focal: the source annotation (``focal`` in pixels, i.e. PASCAL's ``focal * viewport``).
        out_size: ``(H, W)`` of the crop.
        bbox: optional object box ``(x0, y0, x1, y1)`` in source pixels.
        out_scale: extra down-scaling for CPU work (the crop's camera then has focal ``3000 * out_scale``).

    Returns:
        ``(crop, info)``: the crop as a ``PIL.Image`` and a :class:`CropInfo`.
    """
    from PIL import Image

    r = normalisation_scale(distance, focal) * out_scale
    h_out, w_out = int(out_size[0]), int(out_size[1])
    src = image
    k = 1
    if r < 0.5:  # pre-reduce by an integer factor so the resampling below does not alias
        k = int(math.floor(1.0 / r))
        if k > 1:
            src = image.reduce(k)
    r_eff = r * k  # scale from the (possibly reduced) source
    px, py = principal[0] / k, principal[1] / k
    # output pixel centre x_o + 0.5 maps to source x_s = (x_o + 0.5 - W/2) / r_eff + px.
    a = 1.0 / r_eff
    hw, hh = (w_out / 2.0) * a, (h_out / 2.0) * a  # half the crop's extent in source pixels
    # Cut the source window the crop samples, with a 2-pixel margin, at integer offsets: PIL fills
    # what lies outside the image with zeros, so samples near an edge blend with black as in a larger
    # black image (PIL's transform alone clamps to the edge pixel), and the arithmetic below only sees
    # the principal point relative to the window: content moved by whole pixels (multiples of k after a
    # reduction) gives the same crop to the bit when the principal point is a multiple of 1/2.
    x_lo = math.floor(px) - math.ceil(hw) - 2
    y_lo = math.floor(py) - math.ceil(hh) - 2
    x_hi = math.floor(px) + math.ceil(hw) + 3
    y_hi = math.floor(py) + math.ceil(hh) + 3
    window = src.crop((x_lo, y_lo, x_hi, y_hi))
    c = (px - x_lo) - hw
    f = (py - y_lo) - hh
    # PIL samples the source at (a*(x+0.5) + c) for output pixel x (pixel-centre convention)
    crop = window.transform(
        (w_out, h_out), Image.Transform.AFFINE, (a, 0.0, c, 0.0, a, f), resample=Image.Resampling.BILINEAR, fillcolor=0
    )
    info = CropInfo(scale=r, principal_src=(float(principal[0]), float(principal[1])), out_size=(h_out, w_out))
    if bbox is not None:
        lo = info.to_crop(np.array(bbox[:2]))
        hi = info.to_crop(np.array(bbox[2:]))
        info.bbox = (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))
    return crop, info


# --------------------------------------------------------------------------------------------
# Errors and metrics
# --------------------------------------------------------------------------------------------


def rotation_error(rot_pred: torch.Tensor, rot_gt: torch.Tensor) -> torch.Tensor:
    """Geodesic rotation error ``||logm(R_pred^T R_gt)||_F / sqrt(2)`` in radians, ``(...,)``.

    Computed as ``arccos(clip((tr(R_pred^T R_gt) - 1) / 2, -1, 1))`` but evaluated as
    ``atan2(sin, cos)`` with ``sin = ||vee(M - M^T)|| / 2``: the same value, accurate to machine
    precision near 0 and pi (where ``arccos`` and ``scipy.linalg.logm`` lose precision), and with a
    finite gradient away from exactly 0. NaN or infinite input gives ``pi / 2`` (NeMo's convention).

    Args:
        rot_pred, rot_gt: ``(..., 3, 3)`` rotation matrices.
    """
    rot_pred = torch.as_tensor(rot_pred)
    rot_gt = torch.as_tensor(rot_gt, dtype=rot_pred.dtype)
    m = rot_pred.transpose(-1, -2) @ rot_gt
    cos = ((m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]) - 1.0) / 2.0
    skew = torch.stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], dim=-1)
    sin = skew.norm(dim=-1) / 2.0
    err = torch.atan2(sin, cos.clamp(-1.0, 1.0))
    bad = ~(torch.isfinite(rot_pred).flatten(-2).all(-1) & torch.isfinite(rot_gt).flatten(-2).all(-1))
    return torch.where(bad, torch.full_like(err, math.pi / 2), err)


def pose_error(poses_pred: torch.Tensor, poses_gt: torch.Tensor) -> torch.Tensor:
    """Rotation error (radians) between ``(..., 3+)`` poses (azimuth, elevation, theta[, distance])."""
    return rotation_error(
        pose_to_rotation(torch.as_tensor(poses_pred, dtype=torch.float64)),
        pose_to_rotation(torch.as_tensor(poses_gt, dtype=torch.float64)),
    )


@dataclass
class PoseMetrics:
    """The field's standard pose metrics over a set of images.

    Attributes:
        n: number of images.
        acc_pi_6: fraction with error below pi/6 (30 degrees).
        acc_pi_18: fraction with error below pi/18 (10 degrees).
        median_error_deg: median error in degrees.
    """

    n: int
    acc_pi_6: float
    acc_pi_18: float
    median_error_deg: float

    def to_dict(self) -> dict:
        return {
            "n": self.n,
            "acc_pi_6": self.acc_pi_6,
            "acc_pi_18": self.acc_pi_18,
            "median_error_deg": self.median_error_deg,
        }


def pose_metrics(errors: torch.Tensor | np.ndarray | Sequence[float]) -> PoseMetrics:
    """Acc@pi/6, Acc@pi/18 and median error (degrees) of rotation errors given in radians.

    NaN errors count as pi/2 (NeMo's convention). An empty input gives NaN metrics with ``n = 0``.
    """
    e = np.asarray(torch.as_tensor(errors, dtype=torch.float64).cpu(), dtype=np.float64).reshape(-1)  # cpu: metrics
    e = np.where(np.isfinite(e), e, math.pi / 2)
    if e.size == 0:
        return PoseMetrics(0, float("nan"), float("nan"), float("nan"))
    return PoseMetrics(
        n=int(e.size),
        acc_pi_6=float(np.mean(e < math.pi / 6)),
        acc_pi_18=float(np.mean(e < math.pi / 18)),
        median_error_deg=float(np.degrees(np.median(e))),
    )
