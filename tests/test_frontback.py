"""nvsm.frontback: the candidate poses, the decision among refined candidates (with a stand-in
estimator whose losses are known) and what an evaluation's rows record. The decision on features
rendered from the car-shaped mesh is in test_car_mesh.py."""

from __future__ import annotations

import math

import pytest
import torch

from nvsm import frontback


def test_twin_poses_known_values():
    p = torch.tensor([[0.5, 0.2, 0.1, 5.0]])
    t = frontback.twin_poses(p)
    assert t.shape == (1, 1, 4) and torch.allclose(t[0, 0], torch.tensor([0.5 + math.pi, 0.2, 0.1, 5.0]))
    d = frontback.twin_poses(p, diagonal=True)
    want = torch.tensor(
        [[0.5 + math.pi, 0.2, 0.1, 5.0], [math.pi - 0.5, 0.2, -0.1, 5.0], [2 * math.pi - 0.5, 0.2, -0.1, 5.0]]
    )
    assert torch.allclose(d[0], want, atol=1e-6)


def test_annotate_predictions_records_the_values_before_the_decision():
    gt = [0.3, 0.2, 0.0, 5.0]
    rows = [{"label": "pose"}, {"label": "viewpoint"}, {"label": "pose"}]
    before = torch.tensor([[0.3 + math.pi, 0.2, 0.0, 5.0], [math.pi, 0.1, 0.0, 5.0], [0.3, 0.2, 0.0, 5.0]])
    out = frontback.annotate_predictions(rows, [gt, None, gt], before, torch.tensor([1, 1, 0]))
    assert out == {"turned": 2 / 3, "n_turned": 2}
    assert rows[0]["error_deg_before_frontback"] == pytest.approx(180.0, abs=1e-4)
    assert rows[1]["viewpoint_before_frontback"] == frontback.VIEWPOINTS[int(frontback.viewpoint_bin(math.pi))]
    assert "error_deg_before_frontback" not in rows[2] and rows[2]["frontback_turned"] == 0


class KnownLosses:
    """A stand-in for :class:`nvsm.pose.PoseEstimator`: ``refine`` returns its candidates unchanged
    with the losses given per candidate (in :func:`frontback.twin_poses`' order), ``failed`` where
    given, and records what it was asked."""

    def __init__(self, losses, failed=None):
        self.losses = torch.tensor(losses, dtype=torch.float32).flatten()
        self.failed = (
            torch.zeros_like(self.losses, dtype=torch.bool) if failed is None else torch.tensor(failed).flatten()
        )
        self.calls = []

    def refine(self, fmaps, init, steps=None):
        self.calls.append((fmaps.shape[0], init.clone(), steps))
        return init.clone(), self.losses.clone(), self.failed.clone()


def test_decide_keeps_the_lowest_loss_never_a_failed_candidate():
    poses = torch.tensor([[0.5, 0.2, 0.1, 5.0], [1.0, 0.3, 0.0, 6.0], [2.0, 0.1, 0.0, 5.0]])
    loss = torch.tensor([0.4, 0.2, 0.5])
    fmaps = torch.zeros(3, 4, 2, 3)
    # image 0: its twin is better (0.1 < 0.4); image 1: the prediction stays (0.3 > 0.2); image 2: the
    # twin's loss is lower but its refinement failed, and a non-finite loss never wins either
    est = KnownLosses([[0.1], [0.3], [0.05]], failed=[[False], [False], [True]])
    chosen, chosen_loss, turned = frontback.decide(est, fmaps, poses, loss, steps=7)
    assert turned.tolist() == [1, 0, 0] and chosen_loss.tolist() == pytest.approx([0.1, 0.2, 0.5])
    assert torch.allclose(chosen[0], frontback.twin_poses(poses)[0, 0]) and torch.equal(chosen[1:], poses[1:])
    assert est.calls[0][0] == 3 and est.calls[0][2] == 7  # one feature map per candidate, the steps passed on
    nan = KnownLosses([[float("nan")], [0.3], [0.6]])
    assert frontback.decide(nan, fmaps, poses, loss)[2].tolist() == [0, 0, 0]
    # diagonal: three candidates per image, their feature maps repeated in order; the third wins for image 0
    diag = KnownLosses([[0.3, 0.9, 0.05], [0.5, 0.6, 0.7], [0.6, 0.1, 0.9]])
    chosen, _, turned = frontback.decide(diag, fmaps, poses, loss, diagonal=True)
    assert turned.tolist() == [3, 0, 2] and diag.calls[0][0] == 9
    assert torch.allclose(chosen[2], frontback.twin_poses(poses, diagonal=True)[2, 1])
    with pytest.raises(ValueError, match="loss"):
        frontback.decide(est, fmaps, poses, loss[:2])
