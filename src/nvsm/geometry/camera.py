"""The pinhole :class:`Camera`, projection of world and camera-frame points to pixels, feature-grid cells.

The conventions are those of :mod:`nvsm.geometry` (its docstring).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from nvsm.checks import check_shape
from nvsm.geometry.poses import check_poses, pose_to_extrinsics

CANONICAL_FOCAL = 3000.0
"""Focal length (pixels) of every crop after normalisation (NeMo)."""


MIN_DEPTH = 1e-4
"""Points closer to the camera plane than this (in world units) count as behind the camera."""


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
        poses: ``(B, 4)`` poses (see :mod:`nvsm.geometry`).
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
