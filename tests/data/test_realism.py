"""The realism options of ``nvsm data synth`` (:mod:`nvsm.data.realism`): known answers."""

import math

import numpy as np
import pytest
import torch
from PIL import Image

from nvsm.data import realism as R
from nvsm.data.asset_types import AssetError
from nvsm.data.lamps import HEAD_RGB, TAIL_RGB
from nvsm.data.synth import SynthConfig


def _atlas() -> Image.Image:
    """A 32x32 atlas: a red-white livery (body), a tail-lamp and a head-lamp block, a dark glass block."""
    a = np.zeros((32, 32, 4), np.uint8)
    a[..., 3] = 255
    a[:, :16, :3] = (200, 40, 40)  # red body
    a[:, 16:, :3] = (230, 230, 230)  # white body
    a[0:4, 0:8, :3] = TAIL_RGB
    a[4:8, 0:8, :3] = HEAD_RGB
    a[8:12, 0:8, :3] = (30, 35, 45)  # glass: dark
    return Image.fromarray(a, "RGBA")


@pytest.mark.parametrize("mode", [dict(paint=1.0), dict(pattern=1.0), dict(jitter=0.8)])
def test_body_paint_keeps_lamps_and_glass(mode):
    """Lamps (the exact strip colours) and dark texels keep their colour; the body changes."""
    kw = dict(paint=0.0, jitter=0.0, pattern=0.0) | mode
    src = np.asarray(_atlas())
    changed = 0
    for seed in range(6):
        out = np.asarray(R.body_texture(_atlas(), np.random.default_rng(seed), **kw))
        assert out.shape == src.shape and np.array_equal(out[..., 3], src[..., 3])
        assert np.array_equal(out[0:12, 0:8], src[0:12, 0:8])  # tail lamp red, head lamp, glass
        changed += int(np.abs(out[16:, :, :3].astype(int) - src[16:, :, :3]).max() > 20)
    assert changed >= 5  # the body is recoloured (a paint may be near the livery once)


def test_body_paint_off_returns_the_atlas():
    tex = _atlas()
    assert R.body_texture(tex, np.random.default_rng(0), 0.0, 0.0, 0.0) is tex


def test_keep_mask_ramp():
    """Value below KEEP_DARK_BELOW: kept (1); at BODY_FROM or above: body (0); linear between."""
    v = np.array([0.1, R.KEEP_DARK_BELOW, (R.KEEP_DARK_BELOW + R.BODY_FROM) / 2, R.BODY_FROM, 0.9])
    tex = np.zeros((1, 5, 4), np.uint8)
    tex[0, :, 2] = np.rint(v * 255)
    k = R.keep_mask(tex)[0]
    assert k[0] == 1.0 and k[3] == 0.0 and k[4] == 0.0
    assert abs(k[2] - 0.5) < 0.02  # half way (rounding of the value to 1/255)


def test_street_elevation_share():
    """80% of ``street`` elevations in 0-20 degrees, the rest in 20-40: the seeded share lies within
    4 binomial standard deviations of 0.8."""
    rng = np.random.default_rng(0)
    n = 4000
    el = np.degrees([R.sample_elevation(rng, "street") for _ in range(n)])
    assert el.min() >= 0.0 and el.max() <= 40.0
    share = float(np.mean(el <= 20.0))
    assert abs(share - R.STREET_SHARE) <= 4 * math.sqrt(R.STREET_SHARE * (1 - R.STREET_SHARE) / n)
    with pytest.raises(ValueError, match="elevation_dist"):
        R.sample_elevation(rng, "web")


def test_wide_light_is_on_the_camera_side():
    rng = np.random.default_rng(1)
    for _ in range(200):
        lt = R.sample_wide_light(rng)
        v = np.asarray(lt["light_dir"])
        assert abs(np.linalg.norm(v) - 1) < 1e-9 and v[2] >= -0.2 and v[1] >= -0.3
        assert 0.1 <= lt["ambient"] <= 0.65 and 0.55 <= lt["intensity"] <= 1.5


def test_stretched_shapes_bounds():
    """A stretched box's bounds are its bounds times the factors (the shapes are centred)."""
    box = np.array([[x, y, z] for x in (-0.2, 0.2) for y in (-0.5, 0.5) for z in (-0.15, 0.15)])
    out = R.stretched_point_sets([box], 0.1, np.random.default_rng(0), draws=5)
    assert len(out) == 5
    f = R.sample_stretch(np.random.default_rng(0), 0.1)  # the first draw of the same stream
    np.testing.assert_allclose(out[0].max(0), box.max(0) * f)
    np.testing.assert_allclose(out[0].min(0), box.min(0) * f)
    for s in out:
        ratio = s.max(0) / box.max(0)
        assert np.all((ratio >= 0.9) & (ratio <= 1.1))
    assert R.stretched_point_sets([box], 0.0, np.random.default_rng(0))[0] is box


def test_draw_image_defaults_change_nothing():
    pose = np.array([1.0, 0.2, 0.0, 5.0])
    light = {"light_dir": [0, 0, 1], "ambient": 0.3, "intensity": 1.0}
    d = R.draw_image(SynthConfig(), _atlas(), pose, light, lambda k: np.random.default_rng(0))
    assert d.pose is pose and d.light is light and d.render == {} and d.extra == {}


def test_check_config_names_the_field():
    for kw, field in (
        (dict(body_paint=1.5), "body_paint"),
        (dict(lighting="sun"), "lighting"),
        (dict(elevation_dist="web"), "elevation_dist"),
        (dict(stretch_max=0.9), "stretch_max"),
        (dict(background_dir="/no/such/folder"), "background_dir"),
    ):
        with pytest.raises(ValueError, match=field):
            R.check_config(SynthConfig(**kw))


def _boxes_overlap(a, b) -> bool:
    return min(a[2], b[2]) > max(a[0], b[0]) and min(a[3], b[3]) > max(a[1], b[1])


def test_free_windows_never_overlap_a_box():
    boxes = [(100, 40, 300, 160), (500, 0, 620, 375), (800, 200, 1000, 300)]
    wins = R.free_windows((375, 1242), boxes, 336 / 128, np.random.default_rng(0), keep=1000, tries=3000)
    assert len(wins) > 20
    for w in wins:
        assert not any(_boxes_overlap(w, b) for b in boxes)
        assert 0 <= w[0] and w[2] <= 1242 and 0 <= w[1] and w[3] <= 375
        assert abs((w[2] - w[0]) / (w[3] - w[1]) - 336 / 128) < 1e-9


def test_street_backgrounds_avoid_labelled_objects(tmp_path):
    """A KITTI-style folder whose labelled objects are pure red on a grey street: no crop holds red."""
    (tmp_path / "image_2").mkdir()
    (tmp_path / "label_2").mkdir()
    boxes = {"000000": [(40, 20, 120, 60), (200, 0, 230, 90)], "000001": [(0, 50, 80, 90)]}
    for stem, bs in boxes.items():
        img = np.full((90, 300, 3), 110, np.uint8)
        img += np.random.default_rng(0).integers(0, 20, img.shape, dtype=np.uint8)
        lines = []
        for x0, y0, x1, y1 in bs:
            img[y0:y1, x0:x1] = (255, 0, 0)
            lines.append(f"Car 0.00 0 0.0 {x0} {y0} {x1 - 1} {y1 - 1} 1.5 1.6 3.9 0 1.6 20 0")
        lines.append("DontCare -1 -1 -10 250 10 270 30 -1 -1 -1 -1000 -1000 -1000 -10")
        img[10:30, 250:270] = (255, 0, 0)
        Image.fromarray(img).save(tmp_path / "image_2" / f"{stem}.png")
        (tmp_path / "label_2" / f"{stem}.txt").write_text("\n".join(lines) + "\n")
    street = R.StreetBackgrounds(tmp_path, (16, 42), seed=0)
    rng = np.random.default_rng(0)
    for split in ("train", "test"):
        for _ in range(100):
            c = street.crop(split, rng).astype(int)
            assert c.shape == (16, 42, 3)
            assert not np.any((c[..., 0] - c[..., 1] > 60) & (c[..., 0] > 150))  # no red object pixel
    with pytest.raises(AssetError, match="no photos"):
        R.StreetBackgrounds(tmp_path / "label_2", (16, 42))


def test_read_kitti_boxes_errors(tmp_path):
    p = tmp_path / "x.txt"
    p.write_text("Car 0 0 0 1 2 3\n")
    with pytest.raises(AssetError, match="x.txt:1"):
        R.read_kitti_boxes(p)


def test_stretched_render_matches_stretched_vertices():
    """The renderer's ``stretch`` shows the mesh whose vertices are scaled by the factors: the mask's
    box equals the projected box of the stretched vertices within 1.5 pixels, and not the unstretched one."""
    from nvsm.data.procedural import procedural_instances
    from nvsm.data.synth import MeshRenderer
    from nvsm.geometry import Camera, make_poses, project_points

    mesh = procedural_instances("car", seed=0)[0]
    h, w = 96, 168  # the whole car inside the crop
    pose = (0.6, 0.25, 0.0, 5.0)
    focal, pr = 500.0, (w / 2, h / 2)
    renderer = MeshRenderer((h, w), supersample=2)
    try:
        f = (1.1, 0.9, 1.1)
        mask = renderer.render(mesh, pose, focal, pr, stretch=f)[..., 3] >= 128
    finally:
        renderer.ctx.release()
    ys, xs = np.nonzero(mask)
    cam = Camera(focal, (h, w), torch.tensor(pr, dtype=torch.float64))
    boxes = []
    for factors in (f, (1.0, 1.0, 1.0)):
        v = torch.from_numpy(mesh.vertices * np.asarray(factors)).double()
        uv = project_points(v, make_poses(*pose, dtype=torch.float64), cam)[0][0].numpy()
        boxes.append((uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()))
    got = (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)
    assert max(abs(a - b) for a, b in zip(got, boxes[0])) <= 1.5
    assert max(abs(a - b) for a, b in zip(got, boxes[1])) > 2.0


def _street_folder(root):
    (root / "image_2").mkdir(parents=True)
    (root / "label_2").mkdir()
    img = np.random.default_rng(0).integers(60, 160, (120, 400, 3)).astype(np.uint8)
    Image.fromarray(img).save(root / "image_2" / "000000.png")
    (root / "label_2" / "000000.txt").write_text("Car 0.00 0 0.0 150 30 250 100 1.5 1.6 3.9 0 1.6 20 0\n")
    return root


@pytest.mark.slow
def test_build_with_every_option_keeps_the_annotation_right(tmp_path):
    """A procedural build with every option on: elevations from the street distribution, each
    record's stretch stored and its mask where the pose projects the stretched mesh, the cuboid
    ranges those of the stretched shapes; the backgrounds folder at share 0 changes no image."""
    from nvsm.data.format import Dataset
    from nvsm.data.synth import _rng, build_synth, load_instances
    from nvsm.geometry import Camera, make_poses, project_points
    from nvsm.mesh import cuboid_dimensions_from_points

    street = _street_folder(tmp_path / "street")
    base = dict(categories=("car",), n_train=6, n_test=1, scale=0.25, seed=2, procedural=True, occlusion_levels=(0,))
    cfg = SynthConfig(
        **base,
        body_paint=0.5,
        body_pattern=0.2,
        specular_max=0.5,
        lighting="wide",
        background_dir=str(street),
        elevation_dist="street",
        stretch_max=0.1,
    )
    ds = Dataset(build_synth(tmp_path / "all", cfg, progress=False))
    meshes = {m.spec.name: m for m in load_instances("car", cfg)}
    split = ds.split("car", "train")
    for r in split.records:
        assert 0.0 <= math.degrees(r.elevation) <= 40.0 + 1e-9
        f = np.asarray(r.extra["stretch"])
        assert f.shape == (3,) and np.all(np.abs(f - 1) <= 0.1)
        cam = Camera(r.focal, (r.height, r.width), torch.tensor(r.principal, dtype=torch.float64))
        v = torch.from_numpy(meshes[r.instance].vertices * f).double()
        uv = project_points(v, make_poses(*r.pose, dtype=torch.float64), cam)[0][0].numpy()
        ys, xs = np.nonzero(np.asarray(Image.open(split.mask_path(r))) > 127)
        x0, x1 = max(0, uv[:, 0].min()), min(r.width, uv[:, 0].max())
        y0, y1 = max(0, uv[:, 1].min()), min(r.height, uv[:, 1].max())
        assert abs(xs.min() - x0) <= 1.5 and abs(xs.max() + 1 - x1) <= 1.5
        assert abs(ys.min() - y0) <= 1.5 and abs(ys.max() + 1 - y1) <= 1.5
    shapes = [m.vertices for m in meshes.values()]
    want = cuboid_dimensions_from_points(R.stretched_point_sets(shapes, 0.1, _rng(2, "stretch-ranges", "car")))
    np.testing.assert_allclose(ds.meta["generator"]["cuboid_ranges"]["car"], want)
    assert ds.meta["generator"]["street_backgrounds"]["train"] == ["000000.png"]

    plain = Dataset(build_synth(tmp_path / "plain", SynthConfig(**base), progress=False))
    off = Dataset(
        build_synth(
            tmp_path / "off", SynthConfig(**base, background_dir=str(street), background_share=0.0), progress=False
        )
    )
    assert plain.meta["content_sha256"] == off.meta["content_sha256"]
    assert plain.meta["content_sha256"] != ds.meta["content_sha256"]
