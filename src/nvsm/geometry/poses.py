"""Poses ``(..., 4)`` = (azimuth, elevation, theta, distance) and their rotations, camera centres and flips.

The conventions are those of :mod:`nvsm.geometry` (its docstring).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from nvsm.checks import check_finite, check_shape

POSE_FIELDS = ("azimuth", "elevation", "theta", "distance")
"""Column order of pose tensors."""


CANONICAL_DISTANCE = 5.0
"""Distance of every object after crop normalisation (NeMo)."""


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
