"""Known answers of the coarse 8-bin viewpoint metric."""

import math

import numpy as np
import pytest

from nvsm.metrics import (
    VIEWPOINTS,
    coarse_markdown,
    coarse_viewpoint_metrics,
    front_back_mirror,
    left_right_mirror,
    viewpoint_bin,
    viewpoint_centre,
)


def deg(*xs):
    return np.radians(np.array(xs, dtype=np.float64))


def test_bins_and_edges():
    # bin k covers [45k - 22.5, 45k + 22.5): the lower edge belongs to the bin, the upper one to the next
    got = viewpoint_bin(
        deg(0, 22.4999, 22.5, 44.9, 67.5, 90, 157.5, 180, 202.4, 315, 337.4999, 337.5, 359, -1, 360, 720 + 90)
    )
    assert got.tolist() == [0, 0, 1, 1, 2, 2, 4, 4, 4, 7, 7, 0, 0, 0, 0, 2]
    assert [VIEWPOINTS[k] for k in viewpoint_bin(deg(0, 45, 90, 135, 180, 225, 270, 315))] == list(VIEWPOINTS)
    assert int(viewpoint_bin(math.radians(359))) == 0  # 359 degrees is front
    assert viewpoint_centre("front_left") == pytest.approx(math.pi / 4) and viewpoint_centre("rear") == pytest.approx(
        math.pi
    )
    with pytest.raises(ValueError, match="finite"):
        viewpoint_bin([float("nan")])
    with pytest.raises(ValueError, match="unknown"):
        viewpoint_centre("top")


def test_mirrors():
    # front/back: a -> 180 - a; left/right: a -> 360 - a
    assert [VIEWPOINTS[k] for k in front_back_mirror(np.arange(8))] == [
        "rear",
        "rear_left",
        "left",
        "front_left",
        "front",
        "front_right",
        "right",
        "rear_right",
    ]
    assert [VIEWPOINTS[k] for k in left_right_mirror(np.arange(8))] == [
        "front",
        "front_right",
        "right",
        "rear_right",
        "rear",
        "rear_left",
        "left",
        "front_left",
    ]
    for k in range(8):  # the bin of the mirrored centre azimuth
        c = 45.0 * k
        assert int(front_back_mirror(k)) == int(viewpoint_bin(math.radians(180 - c)))
        assert int(left_right_mirror(k)) == int(viewpoint_bin(math.radians(360 - c)))


def test_coarse_metrics_known_answer():
    labels = ["front", "front", "front_left", "front_left", "rear_left", "rear", "rear", "front_left"]
    pred = deg(10, 180, 40, 315, 140, 170, float("nan"), 135)
    #          hit  f/b+opp hit  l/r   hit   hit   failed  f/b
    m = coarse_viewpoint_metrics(pred, labels)
    assert m["n"] == 8 and m["n_failed"] == 1
    assert m["accuracy"] == pytest.approx(4 / 8)
    assert m["per_view"]["front"] == {"n": 2, "accuracy": 0.5}
    assert m["per_view"]["front_left"]["accuracy"] == pytest.approx(1 / 3)
    assert m["per_view"]["rear"] == {"n": 2, "accuracy": 0.5}
    assert set(m["per_view"]) == {"front", "front_left", "rear_left", "rear"}
    c = np.array(m["confusion"])
    assert c.sum() == 7  # the failed estimate is not in the matrix
    assert (
        c[0, 0] == 1
        and c[0, 4] == 1
        and c[1, 1] == 1
        and c[1, 7] == 1
        and c[1, 3] == 1
        and c[3, 3] == 1
        and c[4, 4] == 1
    )
    # 4 misses: front->rear (front/back and opposite), front_left->front_right (left/right),
    # front_left->rear_left (front/back), rear failed (none)
    assert m["front_back"] == pytest.approx(2 / 8) and m["front_back_of_misses"] == pytest.approx(2 / 4)
    assert m["left_right"] == pytest.approx(1 / 8) and m["left_right_of_misses"] == pytest.approx(1 / 4)
    assert m["opposite"] == pytest.approx(1 / 8) and m["opposite_of_misses"] == pytest.approx(1 / 4)
    assert m["majority_accuracy"] == pytest.approx(3 / 8) and m["chance"] == 1 / 8
    md = coarse_markdown(m, "t")
    assert (
        "| 8-bin accuracy (%) | 50.0 | 33.3 | 100.0 | 50.0 | 50.0 |" in md
        and "| front_left | 0 | 1 | 0 | 1 | 0 | 0 | 0 | 1 |" in md
    )


def test_coarse_metrics_bad_input():
    with pytest.raises(ValueError, match="length"):
        coarse_viewpoint_metrics(deg(0, 1), ["front"])
    with pytest.raises(ValueError, match="unknown"):
        coarse_viewpoint_metrics(deg(0), ["frontal"])
    m = coarse_viewpoint_metrics(deg(0, 90), ["front", "left"])
    assert m["accuracy"] == 1.0 and m["front_back_of_misses"] == 0.0
