"""nvsm.checks: symbolic shape checks and the finite check, with the argument's name in the message."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from nvsm.checks import check_finite, check_shape


def test_check_shape_binds_symbols_and_skips_stars():
    assert check_shape(torch.zeros(2, 5, 3), ["B", "N", 3], "points") == {"B": 2, "N": 5}
    assert check_shape(torch.zeros(4, 4, 7), ["N", "N", "*"], "m") == {"N": 4}
    assert check_shape(torch.zeros(()), [], "scalar") == {}


@pytest.mark.parametrize(
    "x, shape, msg",
    [
        (torch.zeros(2, 3), ["B", "N", 3], r"points: expected 3 dimensions \('B', 'N', 3\), got shape \(2, 3\)"),
        (torch.zeros(2, 5, 4), ["B", "N", 3], r"points: dimension 2 must be 3, got shape \(2, 5, 4\)"),
        (torch.zeros(4, 5), ["N", "N"], r"points: dimension 1 \(N\) must equal 4, got shape \(4, 5\)"),
    ],
)
def test_check_shape_names_the_argument_and_the_dimension(x, shape, msg):
    with pytest.raises(ValueError, match=msg):
        check_shape(x, shape, "points")


def test_check_shape_wants_a_tensor():
    with pytest.raises(TypeError, match="poses: expected a torch.Tensor, got ndarray"):
        check_shape(np.zeros((2, 4)), ["B", 4], "poses")


def test_check_finite_counts_the_bad_values():
    check_finite(torch.tensor([0.0, -1e30, 1e30]), "x")
    with pytest.raises(ValueError, match=r"poses: contains 2 NaN or infinite value\(s\)"):
        check_finite(torch.tensor([[0.0, float("nan")], [float("-inf"), 1.0]]), "poses")
