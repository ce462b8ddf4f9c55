"""Putting a render into a picture (nvsm.data.compositing): premultiplied compositing by hand, the
colour jitter that keeps alpha, greys and brightness, and occluders that cover the share of the
object each OccludedPASCAL3D+ level asks for (a one-colour texture, so each covered pixel is known)."""

from __future__ import annotations

import numpy as np
import pytest

from nvsm.data.backgrounds import Background
from nvsm.data.compositing import OCCLUSION_RANGES, composite, jitter_body_colour, occlude


def test_composite_adds_the_background_through_what_alpha_leaves():
    rgba = np.array([[[100, 0, 0, 128], [0, 0, 0, 0], [10, 20, 30, 255]]], np.uint8)  # premultiplied
    out = composite(rgba, np.full((1, 3, 3), 200, np.uint8))
    # 100 + (1 - 128/255) * 200 = 199.6; 0 + 99.6
    np.testing.assert_array_equal(out, [[[200, 100, 100], [200, 200, 200], [10, 20, 30]]])


def test_colour_jitter_turns_the_hue_and_keeps_alpha_greys_and_brightness():
    rgba = np.zeros((2, 2, 4), np.uint8)
    rgba[0, 0] = (200, 40, 40, 255)  # red
    rgba[0, 1] = (60, 60, 60, 128)  # half-transparent grey, premultiplied (a 120 grey)
    rgba[1, 0] = (0, 0, 0, 0)  # background
    rgba[1, 1] = (40, 200, 40, 255)
    assert jitter_body_colour(rgba, 0.0, np.random.default_rng(0)) is rgba
    out = jitter_body_colour(rgba, 0.3, np.random.default_rng(0))
    np.testing.assert_array_equal(out[..., 3], rgba[..., 3])
    np.testing.assert_array_equal(out[0, 1], rgba[0, 1])  # no saturation: nothing to turn
    np.testing.assert_array_equal(out[1, 0], [0, 0, 0, 0])
    assert abs(int(out[0, 0, :3].max()) - 200) <= 1 and abs(int(out[1, 1, :3].max()) - 200) <= 1  # HSV's value
    assert not np.array_equal(out[0, 0], rgba[0, 0])
    again = jitter_body_colour(rgba, 0.3, np.random.default_rng(0))
    np.testing.assert_array_equal(out, again)  # seeded


@pytest.mark.parametrize("level", [1, 2, 3])
def test_occluders_cover_the_share_of_the_level(level):
    h, w = 48, 64
    image = np.full((h, w, 3), 50, np.uint8)
    mask = np.zeros((h, w), bool)
    mask[12:36, 8:56] = True
    blue = Background("blue", np.tile(np.array([0, 0, 255], np.uint8), (32, 32, 1)))
    out, frac, occ = occlude(image, mask, level, np.random.default_rng(level), [], [blue])
    lo, hi = OCCLUSION_RANGES[level]
    assert lo <= frac <= hi and frac == (occ & mask).sum() / mask.sum()
    assert (out[occ] == (0, 0, 255)).all() and (out[~occ] == 50).all()  # elliptic patches: alpha 0 or 1


def test_an_invisible_object_or_an_unreachable_level_is_refused():
    mask = np.zeros((16, 16), bool)
    image = np.zeros((16, 16, 3), np.uint8)
    grey = Background("grey", np.full((8, 8, 3), 128, np.uint8))
    with pytest.raises(RuntimeError, match="not visible"):
        occlude(image, mask, 1, np.random.default_rng(0), [], [grey])
    mask[4:12, 4:12] = True
    with pytest.raises(RuntimeError, match=r"could not reach occlusion level 0 \(0%-0%\) in 3 tries"):
        occlude(image, mask, 0, np.random.default_rng(0), [], [grey], max_tries=3)
