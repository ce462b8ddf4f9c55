"""The texture atlas (nvsm.data.atlas): parts of known colours and textures baked into one image;
sampling the atlas at each vertex's new UV gives back the colour the part had."""

from __future__ import annotations

import numpy as np
from PIL import Image

from nvsm.data.asset_types import Part
from nvsm.data.atlas import bake_atlas


def tri(offset: float = 0.0, uv=None, image=None, key=None, colour=(1.0, 1.0, 1.0), label="p") -> Part:
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float64) + offset
    return Part(v, np.array([[0, 1, 2]]), None if uv is None else np.asarray(uv, np.float64), image, key, colour, label)


def sample(atlas: Image.Image, uv: np.ndarray) -> np.ndarray:
    """The atlas texel under each UV (``(0, 0)`` bottom left)."""
    a = np.asarray(atlas)
    h, w = a.shape[:2]
    col = np.clip((uv[:, 0] * w).astype(int), 0, w - 1)
    row = np.clip(((1 - uv[:, 1]) * h).astype(int), 0, h - 1)
    return a[row, col]


def test_flat_parts_get_one_patch_per_colour_and_faces_are_offset():
    parts = [tri(0, colour=(1.0, 0.0, 0.0)), tri(1, colour=(0.0, 0.5, 1.0)), tri(2, colour=(1.0, 0.0, 0.0))]
    v, f, uv, atlas = bake_atlas(parts, 64, 512)
    # the two red parts share a group: they come first, the blue one after
    np.testing.assert_array_equal(v, np.concatenate([parts[0].vertices, parts[2].vertices, parts[1].vertices]))
    np.testing.assert_array_equal(f, [[0, 1, 2], [3, 4, 5], [6, 7, 8]])
    colours = sample(atlas, uv)
    assert (colours[:6] == (255, 0, 0, 255)).all() and (colours[6:] == (0, 128, 255, 255)).all()
    # two 4x4 patches with a 2-texel border each: 8x8 cells, shelf-packed 13 wide (sqrt(1.15 * 128))
    assert atlas.size == (13, 16)


def test_a_repeated_texture_is_laid_out_once_per_repeat_and_tinted_by_its_colour():
    pixels = np.arange(4 * 4 * 4, dtype=np.uint8).reshape(4, 4, 4) * 3
    pixels[..., 3] = 255
    image = Image.fromarray(pixels, "RGBA")
    # u runs over two repeats: texel (row 0, col 0) is at u 0.125 and again at 1.125
    uv = [[0.125, 0.875], [1.125, 0.875], [1.875, 0.125]]
    v, f, new_uv, atlas = bake_atlas([tri(uv=uv, image=image, key="t")], 64, 512)
    got = sample(atlas, new_uv)
    np.testing.assert_array_equal(got, [pixels[0, 0], pixels[0, 0], pixels[3, 3]])
    assert atlas.size[0] >= 2 * 4 and (new_uv >= 0).all() and (new_uv <= 1).all()
    half = bake_atlas([tri(uv=uv, image=image, key="t", colour=(0.5, 1.0, 0.0))], 64, 512)
    expected = np.clip(pixels[[0, 0, 3], [0, 0, 3], :3] * [0.5, 1.0, 0.0] + 0.5, 0, 255).astype(np.uint8)
    np.testing.assert_array_equal(sample(half[3], half[2])[:, :3], expected)


def test_a_texture_without_uv_becomes_its_mean_colour():
    pixels = np.zeros((4, 4, 4), np.uint8)
    pixels[:, :2] = (200, 0, 0, 255)
    pixels[:, 2:] = (0, 100, 0, 255)
    _, _, uv, atlas = bake_atlas([tri(image=Image.fromarray(pixels, "RGBA"), key="t")], 64, 512)
    assert (sample(atlas, uv) == (100, 50, 0, 255)).all()


def test_a_too_large_texture_is_shrunk_to_fit_the_atlas():
    image = Image.new("RGBA", (256, 256), (10, 20, 30, 255))
    _, _, uv, atlas = bake_atlas([tri(uv=[[0, 0], [1, 0], [0, 1]], image=image, key="t")], 256, 64)
    assert max(atlas.size) <= 64
    assert (sample(atlas, uv) == (10, 20, 30, 255)).all()
