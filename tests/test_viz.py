"""Known answers for the pictures: PCA colours of features on known axes, the cuboid drawn where
the geometry projects it, and the grids/figures written as PNGs."""

import math

import matplotlib
import numpy as np
import pytest
import torch
from PIL import Image

from nvsm.geometry import Camera, make_poses, project_points
from nvsm.viz import draw_cuboid, pca_rgb, save_figure, save_grid

matplotlib.use("Agg")


def features_on_known_axes(b=2, h=4, w=50, d=8):
    """``(B, H, W, D)`` features ``10 t a + s c + 0.1 u e`` plus a constant, with orthonormal axes ``a, c, e``
    and zero-mean, mutually orthogonal unit patterns ``t, s, u`` over the pixels: the principal axes are
    exactly ``a``, ``c``, ``e``, in that order."""
    g = torch.Generator().manual_seed(0)
    q, _ = torch.linalg.qr(torch.randn(d, d, generator=g, dtype=torch.float64))
    a, c, e = q[:, 0], q[:, 1], q[:, 2]
    m = torch.randn(b * h * w, 3, generator=g, dtype=torch.float64)
    p, _ = torch.linalg.qr(m - m.mean(0))
    t, s, u = p.T
    f = 10 * t[:, None] * a + s[:, None] * c + 0.1 * u[:, None] * e + 3.0 * q[:, 5]
    return f.reshape(b, h, w, d).float(), (t, s, u), (a, c, e)


def monotone(x: np.ndarray, y: np.ndarray) -> bool:
    """``y`` is a monotone (non-decreasing or non-increasing) function of ``x``."""
    dy = np.diff(y[np.argsort(x, kind="stable")].astype(np.int64))
    return bool((dy >= 0).all() or (dy <= 0).all())


def test_pca_rgb_colours_follow_the_principal_axes():
    f, (t, s, u), _ = features_on_known_axes()
    rgb = pca_rgb(f)
    assert rgb.shape == (2, 4, 50, 3) and rgb.dtype == np.uint8
    flat = rgb.reshape(-1, 3)
    # red follows the axis of largest variance, green the second, blue the third
    assert monotone(t.numpy(), flat[:, 0]) and not monotone(t.numpy(), flat[:, 1])
    assert monotone(s.numpy(), flat[:, 1]) and monotone(u.numpy(), flat[:, 2])
    # the 1% / 99% quantiles are stretched to the full range
    for ch in range(3):
        assert flat[:, ch].min() == 0 and flat[:, ch].max() == 255
    # a given basis is used as it is: -a flips red
    _, _, (a, c, e) = features_on_known_axes()
    flipped = pca_rgb(f, basis=torch.stack([-a, c, e], 1).float()).reshape(-1, 3)
    assert monotone(t.numpy(), flipped[:, 0])
    assert np.corrcoef(flat[:, 0].astype(float), flipped[:, 0].astype(float))[0, 1] < -0.99


def test_pca_rgb_mask():
    f, (t, _, _), _ = features_on_known_axes()
    mask = torch.zeros(f.shape[:3], dtype=torch.bool)
    mask[:, 1:3] = True
    wild = f.clone()
    wild[~mask] = 1e3 * torch.randn(int((~mask).sum()), f.shape[-1])  # outliers outside the mask
    rgb = pca_rgb(wild, mask)
    assert (rgb[~mask.numpy()] == 0).all()  # drawn black
    # the fit ignores the pixels outside the mask: red still follows t inside it
    assert monotone(t.reshape(mask.shape)[mask].numpy(), rgb[mask.numpy()][:, 0])
    # fewer than 3 pixels to fit: all black
    few = torch.zeros_like(mask)
    few[0, 0, :2] = True
    assert (pca_rgb(f, few) == 0).all()


def box_pose_camera():
    ranges = ((-0.4, 0.4), (-1.0, 1.0), (-0.3, 0.3))
    pose = [math.radians(35.0), math.radians(20.0), math.radians(5.0), 5.0]
    cam = Camera(300.0, (120, 160), (78.0, 63.0))
    return ranges, pose, cam


def corners_uv(ranges, pose, cam) -> np.ndarray:
    (x0, x1), (y0, y1), (z0, z1) = ranges
    pts = torch.tensor([[x, y, z] for x in (x0, x1) for y in (y0, y1) for z in (z0, z1)], dtype=torch.float64)
    uv, _ = project_points(pts, make_poses(*pose, dtype=torch.float64).reshape(1, 4), cam)
    return uv[0].numpy()


def near(img: np.ndarray, uv, colour=None, r: int = 1) -> bool:
    """A drawn pixel (of ``colour`` if given) within ``r`` pixels of ``uv`` (PIL draws at pixel indices,
    nvsm's continuous coordinates put pixel centres at +0.5: one pixel of slack)."""
    c, rw = int(math.floor(uv[0])), int(math.floor(uv[1]))
    patch = img[max(0, rw - r) : rw + r + 1, max(0, c - r) : c + r + 1].reshape(-1, 3)
    if colour is None:
        return bool((patch.sum(1) > 0).any())
    return bool((patch == np.array(colour)).all(1).any())


def test_draw_cuboid_draws_the_projected_corners_and_edges():
    ranges, pose, cam = box_pose_camera()
    black = Image.new("L", (160, 120))  # a grey image: the drawing is RGB
    out = draw_cuboid(black, ranges, pose, cam, colour=(255, 0, 0), width=1)
    assert out.mode == "RGB" and out.size == (160, 120) and np.asarray(black).max() == 0  # input left alone
    img = np.asarray(out)
    uv = corners_uv(ranges, pose, cam)
    assert ((uv > 5) & (uv < [155, 115])).all()  # the test pose keeps the box inside the picture
    for p in uv:
        assert near(img, p), p
    # the edges join corners differing in one coordinate; the front face (y = y0: corners with bit 1 clear) is green
    green, red = (40, 220, 40), (255, 0, 0)
    n_front = n_back = 0
    for i in range(8):
        for j in range(i + 1, 8):
            mid = (uv[i] + uv[j]) / 2
            if bin(i ^ j).count("1") != 1:
                continue
            front = not (i & 2) and not (j & 2)
            assert near(img, mid, green if front else red), (i, j, front)
            n_front, n_back = n_front + front, n_back + (not front)
    assert (n_front, n_back) == (4, 8)
    # nothing is drawn away from the box: the pixels beyond the corners' extent stay black
    lo, hi = np.floor(uv.min(0)).astype(int) - 2, np.ceil(uv.max(0)).astype(int) + 2
    drawn = img.sum(2) > 0
    assert not drawn[:, : lo[0]].any() and not drawn[:, hi[0] :].any()
    assert not drawn[: lo[1]].any() and not drawn[hi[1] :].any()
    # the pixels drawn are few: 12 one-pixel lines, not a filled area
    assert drawn.sum() < 12 * np.linalg.norm(uv.max(0) - uv.min(0)) * 1.5


def test_draw_cuboid_moves_with_the_pose():
    ranges, pose, cam = box_pose_camera()
    a = np.asarray(draw_cuboid(Image.new("RGB", (160, 120)), ranges, pose, cam, width=1))
    turned = [pose[0] + math.pi, *pose[1:]]
    b = np.asarray(draw_cuboid(Image.new("RGB", (160, 120)), ranges, turned, cam, width=1))
    # seen from behind, the front face (green) is where the back face was
    uv = corners_uv(ranges, turned, cam)
    front = [i for i in range(8) if not i & 2]
    assert near(b, (uv[front[0]] + uv[front[1]]) / 2, (40, 220, 40))
    assert not np.array_equal(a, b)


def test_save_grid_places_images_in_rows(tmp_path):
    red = np.zeros((20, 30, 3), np.uint8)
    red[..., 0] = 255
    blue = np.zeros((20, 30, 3), np.uint8)
    blue[..., 2] = 255
    green = np.zeros((20, 30, 3), np.uint8)
    green[..., 1] = 255
    path = save_grid([red, blue, green], tmp_path / "sub" / "grid.png", titles=["r", "b", "g"], cols=2)
    assert path == tmp_path / "sub" / "grid.png"
    png = np.asarray(Image.open(path).convert("RGB")).astype(int)

    def where(rgb):
        ys, xs = np.nonzero((np.abs(png - np.array(rgb)) <= 2).all(2))
        assert len(xs) > 100, rgb
        return xs.mean(), ys.mean()

    (xr, yr), (xb, yb), (xg, yg) = where((255, 0, 0)), where((0, 0, 255)), where((0, 255, 0))
    assert xr < xb and abs(yr - yb) < 5  # first row: red, then blue
    assert yg > yr + 10 and abs(xg - xr) < 5  # second row, first column: green
    assert not matplotlib.pyplot.get_fignums()  # the figure was closed


def test_save_figure_creates_the_folder_and_closes(tmp_path):
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots()
    ax.plot([0, 1], [0, 1])
    path = save_figure(fig, tmp_path / "a" / "b" / "f.png")
    assert path.is_file() and Image.open(path).format == "PNG"
    assert fig.number not in plt.get_fignums()


@pytest.mark.parametrize("n", [0, 2])
def test_pca_rgb_too_few_pixels(n):
    f = torch.randn(1, 1, n, 4)
    assert pca_rgb(f).shape == (1, 1, n, 3) and (pca_rgb(f) == 0).all()
