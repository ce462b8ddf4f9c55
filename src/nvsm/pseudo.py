"""Pseudo-labels: calibrated thresholds, selection, and pseudo-labelled records.

Shared by NVSM's EM (:mod:`nvsm.nvsm`, which selects among match scores of synthesized views) and
the baselines' pseudo-label protocol (:mod:`nvsm.baselines.protocol`, which thresholds the
confidences of a model's predictions). The idea is the same in both:

* **calibration** (:func:`calibrate`): raw scores depend on the model (ImageNet trunk features
  score around 0.4, trained ones above 0.9, a softmax product or NeMo's ``1 - loss`` something
  else), so ``tau`` applies to scores divided by a reference, the ``quantile`` (0.95) of the
  pool's scores. ``tau = 0.9`` reads "at least 90% of the score that the best 5% of the pool reach";
* **selection**: :func:`select_pseudo_labels` (per synthesized view, with ``tau`` lowered when too
  few pass) and :func:`select_confident` (one threshold on calibrated confidences);
* **records** (:func:`pseudo_record`, :func:`pseudo_records`): an unlabelled record with the
  predicted pose in place of its ground truth (nothing of the ground truth is kept), and
  :func:`pseudo_stats`, the accuracy of the kept pseudo-labels against the ground truth that
  training never sees.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import torch

from nvsm.checks import check_shape
from nvsm.data.format import Annotation
from nvsm.geometry import pose_error

__all__ = [
    "PseudoLabels",
    "calibrate",
    "pseudo_record",
    "pseudo_records",
    "pseudo_stats",
    "select_confident",
    "select_pseudo_labels",
]


def calibrate(best: torch.Tensor, quantile: float = 0.95) -> float:
    """The reference score of a pool: the ``quantile`` of its finite scores ``best (N,)`` (scores are
    divided by it before ``tau`` applies; see the module docstring). ``nan`` when none is finite."""
    finite = best[torch.isfinite(best)]
    if finite.numel() == 0:
        return float("nan")
    return float(torch.quantile(finite if finite.is_floating_point() else finite.float(), quantile))


@dataclass
class PseudoLabels:
    """One round's pseudo-labels: ``index (N,)`` into the unlabelled pool, ``poses (N, 4)``,
    ``score (N,)`` (calibrated), ``view (N,)`` the synthesized view each came from, and the
    threshold actually used."""

    index: torch.Tensor
    poses: torch.Tensor
    score: torch.Tensor
    view: torch.Tensor
    tau: float
    lowered: bool = False

    def __len__(self) -> int:
        return int(self.index.numel())


def select_pseudo_labels(
    scores: torch.Tensor,
    poses: torch.Tensor,
    tau: float = 0.9,
    per_pose: int = 20,
    min_pseudo: int = 1,
    tau_min: float = 0.5,
    tau_decrement: float = 0.05,
) -> PseudoLabels:
    """Pseudo-labels from calibrated match scores.

    Every image goes to the view it matches best (which resolves images claimed by several views);
    per view, its ``per_pose`` best images with a score of at least ``tau`` are kept. If fewer than
    ``min_pseudo`` images pass, ``tau`` is lowered by ``tau_decrement`` while it stays at or above
    ``tau_min``; the result may still be empty.

    Args:
        scores: ``(S, M)`` calibrated scores (views x unlabelled images).
        poses: ``(S, 4)`` the views' poses.

    Raises:
        ValueError: bad shapes or settings.
    """
    s, m = check_shape(scores, ["S", "M"], "scores").values()
    check_shape(poses, [s, 4], "poses")
    if per_pose < 1:
        raise ValueError(f"per_pose: must be >= 1, got {per_pose}")
    if tau_decrement <= 0:
        raise ValueError(f"tau_decrement: must be positive, got {tau_decrement}")
    best, view = scores.max(0)  # (M,)
    t = float(tau)
    lowered = False
    while True:
        keep = []
        ok = best >= t
        for v in torch.unique(view[ok]).tolist():
            idx = torch.nonzero(ok & (view == v)).flatten()
            keep.append(idx[torch.argsort(best[idx], descending=True)[:per_pose]])
        idx = torch.cat(keep) if keep else torch.zeros(0, dtype=torch.long)
        if idx.numel() >= min_pseudo or t - tau_decrement < tau_min - 1e-9:
            break
        t = round(t - tau_decrement, 6)
        lowered = True
    idx = idx.sort().values
    return PseudoLabels(
        index=idx,
        poses=poses[view[idx]].clone(),
        score=best[idx].clone(),
        view=view[idx].clone(),
        tau=t,
        lowered=lowered,
    )


def select_confident(
    conf: torch.Tensor, tau: float = 0.9, calibrated: bool = True, quantile: float = 0.95
) -> torch.Tensor:
    """Bool mask ``(N,)`` of the predictions whose confidence ``conf (N,)`` passes ``tau``: divided by
    :func:`calibrate`'s reference first when ``calibrated`` (none kept when that reference is not
    positive), raw otherwise (the paper's literal rule). Non-finite confidences are never kept."""
    conf = conf.double()
    ok = torch.isfinite(conf)
    if not ok.any():
        return torch.zeros_like(ok)
    if calibrated:
        ref = calibrate(conf, quantile)
        if ref <= 0:
            return torch.zeros_like(ok)
        conf = conf / ref
    return ok & (conf >= tau)


def pseudo_record(rec: Annotation, pose: Sequence[float], info: Any = True) -> Annotation:
    """The unlabelled record with a pseudo-label: the ``(azimuth, elevation, theta, distance)``
    given, the crop centre as principal point, and ``extra = {"pseudo_label": info}``; nothing of
    its ground truth is kept (used by NVSM and by the baselines' protocol)."""
    return replace(
        rec,
        azimuth=float(pose[0]),
        elevation=float(pose[1]),
        theta=float(pose[2]),
        distance=float(pose[3]),
        principal=[rec.width / 2.0, rec.height / 2.0],
        extra={"pseudo_label": info},
        label="pose",
        viewpoint=None,
    )


def pseudo_records(records: Sequence[Annotation], poses: torch.Tensor, keep: torch.Tensor) -> list[Annotation]:
    """The kept records (``keep (N,)`` bool) with their predicted ``(N, 4)`` poses (:func:`pseudo_record`)."""
    return [pseudo_record(records[i], poses[i].tolist()) for i in torch.nonzero(keep).flatten().tolist()]


def pseudo_stats(records: Sequence[Annotation], poses: torch.Tensor, keep: torch.Tensor) -> dict[str, Any]:
    """How many were kept and, against the ground truth the training never sees, how accurate:
    ``{"n_pseudo", "pool", "pseudo_acc_pi_6", "pseudo_median_error_deg"}`` (``None`` when none kept)."""
    n = int(keep.sum())
    if n == 0:
        return {"n_pseudo": 0, "pool": len(records), "pseudo_acc_pi_6": None, "pseudo_median_error_deg": None}
    gt = torch.tensor([records[i].pose for i in torch.nonzero(keep).flatten().tolist()], dtype=torch.float64)
    err = pose_error(poses[keep].double(), gt)
    return {
        "n_pseudo": n,
        "pool": len(records),
        "pseudo_acc_pi_6": float((err < math.pi / 6).double().mean()),
        "pseudo_median_error_deg": math.degrees(float(err.median())),
    }
