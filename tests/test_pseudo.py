"""nvsm.pseudo: the calibration reference, the two selections of pseudo-labels and the pseudo-labelled
records, on small hand-made scores and records (known answers)."""

from __future__ import annotations

import math

import pytest
import torch

from nvsm.data.format import Annotation
from nvsm.geometry import make_poses
from nvsm.pseudo import calibrate, pseudo_record, pseudo_records, pseudo_stats, select_confident, select_pseudo_labels


def record(i: int, azimuth: float = 0.0, **kw) -> Annotation:
    """An unlabelled pool image's record (64 x 160 crop, its ground truth at ``azimuth``)."""
    base = dict(
        id=f"u{i}",
        image=f"images/u{i}.jpg",
        category="car",
        azimuth=azimuth,
        elevation=0.2,
        theta=0.0,
        distance=5.0,
        focal=750.0,
        principal=[70.0, 30.0],
        bbox=[10.0, 5.0, 150.0, 60.0],
        height=64,
        width=160,
        instance="i0",
        source="synthetic",
    )
    return Annotation(**{**base, **kw})


def test_calibrate_is_the_quantile_of_the_finite_scores():
    scores = torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0, float("nan"), float("inf")])
    assert calibrate(scores, 0.5) == 3.0
    assert calibrate(scores) == pytest.approx(4.8)  # 0.95 of the way from 1 to 5: 4 + 0.8 (linear)
    assert calibrate(torch.tensor([1, 2, 3]), 0.5) == 2.0  # whole numbers are quantiled as floats
    assert math.isnan(calibrate(torch.tensor([float("nan"), float("-inf")])))


def test_select_confident_divides_by_the_reference_first():
    conf = torch.tensor([0.1, 0.5, 0.95, 1.0])  # reference 0.9925: 0.95 / 0.9925 = 0.957 passes 0.9
    assert select_confident(conf, tau=0.9).tolist() == [False, False, True, True]
    assert select_confident(conf, tau=0.96).tolist() == [False, False, False, True]
    # raw (the paper's literal rule): 0.95 passes 0.9, 0.5 does not
    assert select_confident(torch.tensor([0.3, 0.5]), tau=0.9, calibrated=False).sum() == 0
    assert select_confident(torch.tensor([0.5, 0.95]), tau=0.9, calibrated=False).tolist() == [False, True]
    # never a non-finite confidence; none at all when the reference is not positive or nothing is finite
    assert select_confident(torch.tensor([float("nan"), 1.0, float("inf")]), tau=0.5).tolist() == [False, True, False]
    assert not select_confident(torch.tensor([-1.0, -0.5]), tau=0.1).any()
    assert not select_confident(torch.tensor([float("nan")]), tau=0.1).any()


def test_select_pseudo_labels():
    poses = make_poses(torch.tensor([0.0, 1.0, 2.0]), torch.zeros(3), torch.zeros(3), 5.0)
    scores = torch.tensor(
        [
            [0.95, 0.97, 0.20, 0.99, 0.50],
            [0.10, 0.98, 0.93, 0.30, 0.40],
            [0.00, 0.00, 0.91, 0.00, 0.60],
        ]
    )
    pl = select_pseudo_labels(scores, poses, tau=0.9, per_pose=20, min_pseudo=1)
    assert pl.index.tolist() == [0, 1, 2, 3]
    assert pl.view.tolist() == [0, 1, 1, 0]  # image 1 is claimed by views 0 and 1: it goes to view 1
    assert torch.allclose(pl.poses, poses[pl.view])
    capped = select_pseudo_labels(scores, poses, tau=0.9, per_pose=1, min_pseudo=1)
    assert capped.index.tolist() == [1, 3]  # view 0 keeps image 3 (0.99), view 1 image 1 (0.98)
    lowered = select_pseudo_labels(scores, poses, tau=0.995, per_pose=20, min_pseudo=2, tau_min=0.5, tau_decrement=0.05)
    assert lowered.lowered and lowered.tau < 0.995 and len(lowered) >= 2
    none = select_pseudo_labels(scores - 2.0, poses, tau=0.9, tau_min=0.8)
    assert len(none) == 0 and none.tau == pytest.approx(0.8)


def test_lowering_tau_stops_at_the_first_threshold_that_passes_enough():
    poses = make_poses(torch.tensor([0.0, 1.0]), 0.0, 0.0, 5.0)
    scores = torch.tensor([[0.80, 0.70, 0.10], [0.10, 0.20, 0.60]])
    pl = select_pseudo_labels(scores, poses, tau=0.9, min_pseudo=2, tau_min=0.5, tau_decrement=0.1)
    assert pl.lowered and pl.tau == pytest.approx(0.7) and pl.index.tolist() == [0, 1]
    assert pl.score.tolist() == pytest.approx([0.8, 0.7]) and pl.view.tolist() == [0, 0]
    with pytest.raises(ValueError, match="poses"):
        select_pseudo_labels(scores, poses[:1])
    with pytest.raises(ValueError, match="per_pose"):
        select_pseudo_labels(scores, poses, per_pose=0)


def test_a_pseudo_record_keeps_nothing_of_the_ground_truth():
    rec = record(0, azimuth=1.0, viewpoint="front", extra={"truth": 1})
    p = pseudo_record(rec, [2.0, 0.1, -0.2, 6.0])
    assert p.pose == [2.0, 0.1, -0.2, 6.0] and p.principal == [80.0, 32.0]  # the crop's centre
    assert p.extra == {"pseudo_label": True} and p.label == "pose" and p.viewpoint is None
    assert (p.id, p.image, p.bbox, p.focal) == (rec.id, rec.image, rec.bbox, rec.focal)
    assert rec.pose == [1.0, 0.2, 0.0, 5.0]  # the record itself is left as it was
    recs = [record(i) for i in range(3)]
    kept = pseudo_records(
        recs, torch.tensor([[0.5, 0, 0, 5], [1.5, 0, 0, 5], [2.5, 0, 0, 5]]), torch.tensor([1, 0, 1]).bool()
    )
    assert [r.id for r in kept] == ["u0", "u2"] and [r.azimuth for r in kept] == [0.5, 2.5]


def test_pseudo_stats_measures_the_kept_ones_against_the_ground_truth():
    recs = [record(i, azimuth=0.0) for i in range(4)]
    # azimuth errors 10, 40, 20 degrees (kept) and 170 (not kept)
    poses = torch.tensor([[math.radians(a), 0.2, 0.0, 5.0] for a in (10.0, 40.0, 20.0, 170.0)])
    stats = pseudo_stats(recs, poses, torch.tensor([True, True, True, False]))
    assert stats["n_pseudo"] == 3 and stats["pool"] == 4
    assert stats["pseudo_acc_pi_6"] == pytest.approx(2 / 3)
    # the same elevation and theta: the rotation between the two is about the world's z axis, by the
    # azimuth offset alone; the median of 10, 40 and 20 degrees
    assert stats["pseudo_median_error_deg"] == pytest.approx(20.0, abs=1e-4)
    assert pseudo_stats(recs, poses, torch.zeros(4, dtype=torch.bool)) == {
        "n_pseudo": 0,
        "pool": 4,
        "pseudo_acc_pi_6": None,
        "pseudo_median_error_deg": None,
    }
