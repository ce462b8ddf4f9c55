"""Pseudo-labels balanced by predicted view, and mirror consistency: known answers on small score
matrices, and the NVSMConfig options (off by default)."""

from __future__ import annotations

import math

import pytest
import torch

from nvsm.nvsm import NVSMConfig
from nvsm.pool_select import mirror_consistent, select_balanced, subset
from nvsm.pseudo import PseudoLabels, select_pseudo_labels


def views(*azimuths_deg: float) -> torch.Tensor:
    return torch.tensor([[math.radians(a), 0.1, 0.0, 5.0] for a in azimuths_deg], dtype=torch.float64)


def test_balanced_keeps_every_predicted_view():
    poses = views(0, 10, 180)  # views 0 and 1 share the front bin, view 2 is the rear bin
    # images 0-4 match the front views well, image 5 the rear one less well, image 6 nothing well
    scores = torch.tensor(
        [
            [1.00, 0.98, 0.20, 0.96, 0.10, 0.30, 0.2],
            [0.10, 0.10, 0.97, 0.10, 0.95, 0.20, 0.1],
            [0.10, 0.20, 0.10, 0.10, 0.10, 0.70, 0.3],
        ],
        dtype=torch.float64,
    )
    paper = select_pseudo_labels(scores, poses, tau=0.9, per_pose=20, min_pseudo=1)
    assert paper.index.tolist() == [0, 1, 2, 3, 4]  # the confident ones only: all from the front
    bal = select_balanced(scores, poses, per_bin=2, tau_min=0.5)
    # front bin: its 2 best (0: 1.00, 1: 0.98) of 0-4; rear bin: image 5; image 6 (0.3) is below tau_min
    assert bal.index.tolist() == [0, 1, 5] and bal.tau == 0.5 and not bal.lowered
    assert bal.view.tolist() == [0, 0, 2] and torch.equal(bal.poses, poses[[0, 0, 2]])
    assert bal.score.tolist() == [1.00, 0.98, 0.70]
    assert select_balanced(scores, poses, per_bin=10, tau_min=0.5).index.tolist() == [0, 1, 2, 3, 4, 5]
    with pytest.raises(ValueError, match="per_bin"):
        select_balanced(scores, poses, per_bin=0, tau_min=0.5)


def test_mirror_consistency():
    poses = views(0, 90, 270, 180)
    pl = PseudoLabels(
        index=torch.tensor([0, 1, 2]),
        poses=views(90, 90, 100),  # a refined pseudo-label (100) need not lie on a view
        score=torch.ones(3),
        view=torch.tensor([1, 1, 1]),
        tau=0.9,
    )
    # the mirrored images' best views: image 0 -> 270 (the mirror of 90: consistent), image 1 -> 90
    # (inconsistent), image 2 -> 270 (10 degrees from the mirror of 100, 260)
    mirrored = torch.zeros(4, 3)
    mirrored[2, 0] = mirrored[1, 1] = mirrored[2, 2] = 1.0
    assert mirror_consistent(pl, mirrored, poses, 15.0).tolist() == [True, False, True]
    assert mirror_consistent(pl, mirrored, poses, 5.0).tolist() == [True, False, False]
    kept = subset(pl, mirror_consistent(pl, mirrored, poses, 5.0))
    assert kept.index.tolist() == [0] and len(kept) == 1 and kept.tau == 0.9
    empty = subset(pl, torch.zeros(3, dtype=torch.bool))
    assert mirror_consistent(empty, mirrored, poses, 5.0).numel() == 0
    with pytest.raises(ValueError, match="tolerance"):
        mirror_consistent(pl, mirrored, poses, -1.0)


def test_options_off_by_default():
    cfg = NVSMConfig()
    assert cfg.balance_views == 0 and cfg.mirror_tolerance_deg is None
    with pytest.raises(ValueError, match="balance_views"):
        NVSMConfig(balance_views=-1)
