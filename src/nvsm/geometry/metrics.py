"""Rotation error (the geodesic angle) and the field's pose metrics: Acc@pi/6, Acc@pi/18, median error."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from nvsm.geometry.poses import pose_to_rotation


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
