"""Using a real unlabelled pool well: pseudo-labels balanced over the predicted views, and mirror
consistency (options of :class:`nvsm.nvsm.NVSMConfig`, both off by default).

* **Balanced by predicted view** (:func:`select_balanced`, ``NVSMConfig.balance_views = K``): the
  paper's selection (:func:`nvsm.pseudo.select_pseudo_labels`) keeps, per synthesized view, the
  best images above ``tau``; on a real pool the confident matches crowd into the views that the
  features know best (on street and dealer photos: the front diagonals), and few or no
  pseudo-labels come from the other views. Here every image still goes to the view it matches
  best, the images are grouped by the 8-bin viewpoint (:func:`nvsm.metrics.viewpoint_bin`) of
  that view's azimuth, and each bin keeps its ``K`` best-scoring images whose calibrated score
  reaches ``tau_min``: every predicted view is represented as far as the pool allows.
* **Mirror consistency** (:func:`mirror_consistent`, ``NVSMConfig.mirror_tolerance_deg = T``): a
  left-right mirrored photo of a car at azimuth ``a`` shows the car at ``2 pi - a`` (the categories
  are symmetric). Each pseudo-label's image is also matched mirrored; a pseudo-label is kept only
  when the mirrored image's best view lies within ``T`` degrees of azimuth of the mirrored
  pseudo-label (a car read the wrong way round on one side seldom is on both).

Both act on the calibrated ``(S, M)`` score matrix of one round (views x pool images) and return
what :mod:`nvsm.nvsm` uses: :class:`~nvsm.pseudo.PseudoLabels`, or a keep mask.
"""

from __future__ import annotations

import math

import torch

from nvsm.checks import check_shape
from nvsm.metrics import viewpoint_bin
from nvsm.pseudo import PseudoLabels

VIEW_BINS = 8
"""The predicted views that :func:`select_balanced` balances: 45-degree azimuth bins."""


def select_balanced(scores: torch.Tensor, poses: torch.Tensor, per_bin: int, tau_min: float) -> PseudoLabels:
    """Pseudo-labels balanced over the 8 predicted azimuth bins.

    Args:
        scores: ``(S, M)`` calibrated match scores (views x unlabelled images).
        poses: ``(S, 4)`` the views' poses (azimuth first, radians).
        per_bin: at most this many pseudo-labels per bin, the best-scoring first.
        tau_min: no image below this calibrated score is kept.

    Returns:
        The pseudo-labels, sorted by pool index; ``tau`` is ``tau_min`` and ``lowered`` is false.

    Raises:
        ValueError: bad shapes or ``per_bin < 1``.
    """
    s, m = check_shape(scores, ["S", "M"], "scores").values()
    check_shape(poses, [s, 4], "poses")
    if per_bin < 1:
        raise ValueError(f"per_bin: must be >= 1, got {per_bin}")
    best, view = scores.max(0)  # (M,)
    bins = torch.as_tensor(viewpoint_bin(poses[:, 0].double().numpy()))[view]  # (M,) predicted bin per image
    ok = torch.isfinite(best) & (best >= tau_min)
    keep = []
    for b in range(VIEW_BINS):
        idx = torch.nonzero(ok & (bins == b)).flatten()
        keep.append(idx[torch.argsort(best[idx], descending=True, stable=True)[:per_bin]])
    idx = torch.cat(keep).sort().values
    return PseudoLabels(
        index=idx, poses=poses[view[idx]].clone(), score=best[idx].clone(), view=view[idx].clone(), tau=float(tau_min)
    )


def mirror_consistent(
    pl: PseudoLabels, mirrored_scores: torch.Tensor, poses: torch.Tensor, tolerance_deg: float
) -> torch.Tensor:
    """Bool mask ``(N,)`` of the pseudo-labels whose mirrored image agrees with them.

    Args:
        pl: the round's pseudo-labels (their ``poses``, possibly refined, and pool ``index``).
        mirrored_scores: ``(S, M)`` scores of the mirrored pool images against the same views.
        poses: ``(S, 4)`` the views' poses.
        tolerance_deg: the largest azimuth difference (degrees) between the mirrored image's best
            view and the mirrored pseudo-label ``2 pi - a``.

    Raises:
        ValueError: bad shapes or a negative tolerance.
    """
    s, m = check_shape(mirrored_scores, ["S", "M"], "mirrored_scores").values()
    check_shape(poses, [s, 4], "poses")
    if not tolerance_deg >= 0:
        raise ValueError(f"tolerance_deg: must be >= 0, got {tolerance_deg}")
    if len(pl) == 0:
        return torch.zeros(0, dtype=torch.bool)
    seen = poses[mirrored_scores[:, pl.index].argmax(0), 0].double()  # (N,) the mirrored image's azimuth
    want = (2 * math.pi - pl.poses[:, 0].double()) % (2 * math.pi)
    diff = torch.remainder(seen - want + math.pi, 2 * math.pi) - math.pi
    return diff.abs() <= math.radians(tolerance_deg) + 1e-9


def subset(pl: PseudoLabels, keep: torch.Tensor) -> PseudoLabels:
    """The pseudo-labels where ``keep (N,)`` is true."""
    return PseudoLabels(
        index=pl.index[keep],
        poses=pl.poses[keep],
        score=pl.score[keep],
        view=pl.view[keep],
        tau=pl.tau,
        lowered=pl.lowered,
    )
