r"""The front/back decision: after render-and-compare, the best pose against its turned twins.

The commonest miss of render-and-compare on cars is the car read the wrong way round: the pose
``(a, e, theta)`` where the truth is ``(a + pi, e, theta)``, front for back (or the opposite
diagonal). The initial grid holds both azimuths, but only the best grid pose is refined (NeMo), so
the two ends are compared by the coarse grid score only. This step (not in the paper) compares them
again at the end, on the refined poses, by the evidence that covers the whole image: NeMo's
clutter-robust loss of :mod:`nvsm.pose` (the model's likelihood of the feature map, every cell, the
object's silhouette included):

1. the candidates of each image's predicted pose ``p = (a, e, theta, d)`` are its twin turned by
   ``pi`` in azimuth, ``(a + pi, e, theta, d)``, and with ``diagonal`` also the front/back mirror
   ``(pi - a, e, -theta, d)`` and the left/right mirror ``(-a, e, -theta, d)`` (the opposite diagonal
   of an oblique view: with the twin, the four poses that a car's two-fold symmetries confuse);
2. each candidate is refined by ``steps`` Adam steps of the estimator's own schedule
   (:meth:`nvsm.pose.PoseEstimator.refine`);
3. the image keeps the pose (its own or a candidate's) of the lowest final loss.

On the cuboid a pose and its twin have the same silhouette, so only the features of the two ends
decide; on the car-shaped mesh (:mod:`nvsm.mesh`, ``kind="car"``) the silhouettes differ too.
Switched by :attr:`nvsm.pose.PoseConfig.frontback` (``nvsm eval --front-back``, ``nvsm predict
--front-back``); it costs one more refinement per candidate and image.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, Protocol

import torch

from nvsm.checks import check_shape
from nvsm.geometry import pose_error
from nvsm.metrics import VIEWPOINTS, viewpoint_bin


class Refiner(Protocol):
    """What the decision needs of an estimator (:class:`nvsm.pose.PoseEstimator`)."""

    def refine(
        self, fmaps: torch.Tensor, init: torch.Tensor, steps: int | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]: ...


def twin_poses(poses: torch.Tensor, diagonal: bool = False) -> torch.Tensor:
    """``(B, K, 4)`` candidate poses of ``poses (B, 4)`` (radians): ``K = 1`` (the twin turned by pi) or,
    with ``diagonal``, ``K = 3`` (the twin, the front/back mirror and the left/right mirror; see the
    module docstring). Azimuths are wrapped to ``[0, 2 pi)``."""
    check_shape(poses, ["B", 4], "poses")
    a, e, t, d = poses.unbind(-1)
    cands = [torch.stack([a + math.pi, e, t, d], -1)]
    if diagonal:
        cands.append(torch.stack([math.pi - a, e, -t, d], -1))
        cands.append(torch.stack([-a, e, -t, d], -1))
    out = torch.stack(cands, 1)
    out[..., 0] = torch.remainder(out[..., 0], 2 * math.pi)
    return out


def decide(
    estimator: Refiner,
    fmaps: torch.Tensor,
    poses: torch.Tensor,
    loss: torch.Tensor,
    diagonal: bool = False,
    steps: int | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Keep, per image, the lowest-loss pose among the prediction and its refined candidates.

    Args:
        estimator: the render-and-compare estimator that made the predictions.
        fmaps: ``(B, D, h, w)`` the images' feature maps.
        poses: ``(B, 4)`` the predicted poses; ``loss``: ``(B,)`` their final losses (``1 - confidence``).
        diagonal: add the two mirrored candidates (:func:`twin_poses`).
        steps: Adam steps per candidate (``None``: the estimator's schedule).

    Returns:
        ``(poses (B, 4), loss (B,), turned (B,) int64)``: the chosen poses and losses, and which was
        kept (0: the prediction; ``k >= 1``: candidate ``k - 1`` of :func:`twin_poses`). Candidates whose
        refinement failed (non-finite) are never chosen.
    """
    check_shape(loss, [poses.shape[0]], "loss")
    b = poses.shape[0]
    cands = twin_poses(poses, diagonal)  # (B, K, 4)
    k = cands.shape[1]
    refined, closs, failed = estimator.refine(fmaps.repeat_interleave(k, dim=0), cands.reshape(b * k, 4), steps)
    closs = torch.where(failed | ~torch.isfinite(closs), torch.full_like(closs, float("inf")), closs)
    all_loss = torch.cat([loss.to(closs.device)[:, None], closs.reshape(b, k)], 1)  # (B, 1 + K)
    all_poses = torch.cat([poses.to(refined.device)[:, None], refined.reshape(b, k, 4)], 1)
    turned = all_loss.argmin(1)
    ar = torch.arange(b, device=all_loss.device)
    return all_poses[ar, turned], all_loss[ar, turned], turned


def annotate_predictions(
    rows: Sequence[dict[str, Any]], poses: Sequence[Any], before: torch.Tensor, turned: torch.Tensor
) -> dict[str, Any]:
    """Record the decision in an evaluation's per-image ``rows`` (those of :func:`nvsm.train.evaluate`,
    in place) and summarise it.

    Each row gets ``frontback_turned`` (0: kept; ``k >= 1``: candidate ``k - 1`` of :func:`twin_poses`);
    a turned row also ``pose_before_frontback`` (radians) and, as the row's label allows,
    ``error_deg_before_frontback`` (against ``poses[i]``, the record's ground-truth pose or ``None``)
    or ``viewpoint_before_frontback`` (the 8-bin view of the azimuth before). So one evaluation with the
    step on also gives the step off: every row's value before the decision.

    Args:
        rows: the evaluation's prediction rows, one per image.
        poses: per image, the ground-truth pose ``(4,)`` or ``None``.
        before: ``(N, 4)`` the poses before the decision; ``turned``: ``(N,)`` int64.

    Returns:
        ``{"turned": share of images turned, "n_turned": count}``.
    """
    n_turned = 0
    for i, row in enumerate(rows):
        k = int(turned[i])
        row["frontback_turned"] = k
        if k == 0 or not bool(torch.isfinite(before[i]).all()):
            continue
        n_turned += 1
        row["pose_before_frontback"] = before[i].tolist()
        if poses[i] is not None:
            gt = torch.as_tensor(poses[i], dtype=torch.float64)[None]
            row["error_deg_before_frontback"] = math.degrees(float(pose_error(before[i : i + 1].double(), gt)[0]))
        if row.get("label") == "viewpoint":
            row["viewpoint_before_frontback"] = VIEWPOINTS[int(viewpoint_bin(float(before[i, 0])))]
    return {"turned": n_turned / max(1, len(rows)), "n_turned": n_turned}
