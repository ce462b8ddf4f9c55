"""nvsm.baselines.classification's pose bins (the classifiers' targets and predictions): known bins,
the round trip to bin centres and the settings that cannot be binned."""

from __future__ import annotations

import math

import pytest
import torch

from nvsm.baselines.classification import ClassifierConfig, bins_to_pose, n_bins, pose_to_bins
from nvsm.geometry import make_poses


def test_bin_counts():
    assert n_bins(15.0) == (24, 12, 12) and n_bins(30.0) == (12, 6, 6) and n_bins(180.0) == (2, 1, 1)
    for bad in (0.0, -15.0, 7.0, 40.0):  # must divide 180 (and so 360)
        with pytest.raises(ValueError, match="bin_deg: must divide 180"):
            n_bins(bad)
    with pytest.raises(ValueError, match="bin_deg"):
        ClassifierConfig(bin_deg=7.0)


def test_known_bins_wrap_and_clamp():
    deg = math.radians
    poses = torch.tensor(
        [
            [deg(0.0), 0.0, 0.0, 5.0],  # elevation and theta 0 sit at the start of the middle bins (90 / 15)
            [deg(14.9), deg(-90.0), deg(-90.0), 5.0],  # the first bins
            [deg(-10.0), deg(90.0), deg(89.9), 5.0],  # azimuth -10 wraps to 350; 90 (the end) clamps to the last
            [deg(725.0), deg(44.0), deg(-46.0), 5.0],  # 725 = 2 * 360 + 5
        ],
        dtype=torch.float64,
    )
    assert pose_to_bins(poses, 15.0).tolist() == [[0, 6, 6], [0, 0, 0], [23, 11, 11], [0, 8, 2]]


def test_bins_roundtrip_to_bin_centres():
    poses = make_poses(
        torch.tensor([0.05, 3.0, 6.2]), torch.tensor([0.1, -0.4, 1.2]), torch.tensor([0.0, 0.2, -0.3]), 5.0
    )
    back = bins_to_pose(pose_to_bins(poses.double(), 15.0), 15.0)
    assert torch.all((back[:, :3] - poses[:, :3]).abs() <= torch.tensor(7.5).deg2rad() + 1e-6)
    centres = bins_to_pose(torch.tensor([[0, 0, 0], [23, 11, 11]]), 15.0, distance=7.0)
    want = torch.tensor([[7.5, -82.5, -82.5], [352.5, 82.5, 82.5]]).deg2rad()
    assert torch.allclose(centres[:, :3], want, atol=1e-6) and centres[:, 3].tolist() == [7.0, 7.0]
    assert torch.equal(pose_to_bins(centres.double(), 15.0), torch.tensor([[0, 0, 0], [23, 11, 11]]))
