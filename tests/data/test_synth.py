import json
import math

import numpy as np
import pytest
import torch
from PIL import Image

from common import TINY_CAR_BOAT, tiny_synth_config
from nvsm.data.format import Dataset, DatasetError
from nvsm.data.synth import OCCLUSION_RANGES, SynthConfig, build_synth, load_instances
from nvsm.geometry import Camera, make_poses, project_points


@pytest.fixture(scope="module")
def tiny(tiny_data_car_boat):
    """The session's two-category dataset and the settings it was built with."""
    return tiny_data_car_boat, tiny_synth_config(**TINY_CAR_BOAT)


def test_layout_counts_and_levels(tiny):
    out, cfg = tiny
    ds = Dataset(out)
    assert ds.categories == ["boat", "car"]
    assert ds.meta["source"] == "procedural" and "PROCEDURAL" in ds.meta["generator"]["warning"]
    for cat in ds.categories:
        tr, te = ds.split(cat, "train"), ds.split(cat, "test")
        assert len(tr) == cfg.n_train == 10 and len(te) == cfg.n_test * len(cfg.occlusion_levels) == 12
        # splits by instance
        assert not ({r.instance for r in tr} & {r.instance for r in te})
        assert set(ds.meta["generator"]["instances"][cat]["test"]) >= {r.instance for r in te}
        for r in te:
            lo, hi = OCCLUSION_RANGES[r.occlusion_level]
            assert lo <= r.occlusion <= hi
            assert r.id.endswith(f"_L{r.occlusion_level}")
        h, w = cfg.crop(cat)
        for sp in (tr, te):
            for r in sp:
                assert (r.height, r.width) == (h, w)
                assert Image.open(sp.image_path(r)).size == (w, h)
                assert (
                    0 <= r.azimuth < 2 * math.pi and -math.radians(15) - 1e-9 <= r.elevation <= math.radians(60) + 1e-9
                )


def test_images_match_their_poses(tiny):
    """The rendered object mask lies where the record's pose projects the object's mesh."""
    out, cfg = tiny
    ds = Dataset(out)
    meshes = {m.spec.name: m for m in load_instances("car", cfg)}
    split = ds.split("car", "train")
    for r in split.records[:6]:
        m = meshes[r.instance]
        cam = Camera(r.focal, (r.height, r.width), torch.tensor(r.principal, dtype=torch.float64))
        uv, _ = project_points(torch.from_numpy(m.vertices).double(), make_poses(*r.pose, dtype=torch.float64), cam)
        uv = uv[0].numpy()
        mask = np.asarray(Image.open(split.mask_path(r))) > 127
        ys, xs = np.nonzero(mask)
        # the mask's box equals the projected vertices' box (clipped to the crop) within a pixel
        x0, x1 = max(0, uv[:, 0].min()), min(r.width, uv[:, 0].max())
        y0, y1 = max(0, uv[:, 1].min()), min(r.height, uv[:, 1].max())
        assert abs(xs.min() - x0) <= 1.5 and abs(xs.max() + 1 - x1) <= 1.5
        assert abs(ys.min() - y0) <= 1.5 and abs(ys.max() + 1 - y1) <= 1.5
        assert r.bbox == [float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1)]


def test_deterministic_from_seed(tiny, tmp_path):
    out, cfg = tiny
    again = build_synth(tmp_path / "again", cfg, progress=False)
    assert Dataset(again).meta["content_sha256"] == Dataset(out).meta["content_sha256"]
    other = SynthConfig(**{**cfg.__dict__, "seed": 4, "categories": ("car",)})
    assert (
        Dataset(build_synth(tmp_path / "other", other, progress=False)).meta["content_sha256"]
        != Dataset(out).meta["content_sha256"]
    )


def test_existing_output_is_kept_and_failures_leave_nothing(tiny, tmp_path, monkeypatch):
    out, cfg = tiny
    loaded = []
    monkeypatch.setattr("nvsm.data.synth.load_backgrounds", lambda: loaded.append(1) or [])
    with pytest.raises(FileExistsError, match="pass --overwrite"):
        build_synth(out, cfg, progress=False)
    assert not loaded  # refused before the backgrounds are loaded
    monkeypatch.undo()
    bad = tmp_path / "bad"
    with pytest.raises(ValueError, match="category"):
        build_synth(bad, SynthConfig(categories=("bicycle",), procedural=True), progress=False)
    assert not bad.exists()
    assert not any(p.name.startswith(".bad") for p in tmp_path.iterdir())


def test_dataset_reader_errors(tiny, tmp_path):
    out, _ = tiny
    with pytest.raises(DatasetError, match="dataset.json"):
        Dataset(tmp_path)
    meta = json.loads((out / "dataset.json").read_text())
    (tmp_path / "dataset.json").write_text(json.dumps({**meta, "version": 99}))
    with pytest.raises(DatasetError, match="version"):
        Dataset(tmp_path)
    ds = Dataset(out)
    with pytest.raises(DatasetError, match="category"):
        ds.split("bicycle", "train")
    rec = ds.split("car", "train").records[0]
    broken = tmp_path / "broken.jpg"
    broken.write_bytes(b"not an image")
    split = ds.split("car", "train")
    rec2 = type(rec)(**{**rec.__dict__, "image": str(broken)})
    with pytest.raises(DatasetError, match="broken.jpg"):
        split.load_image(rec2)


def test_realism_options_colour_blur_noise_jpeg():
    """The photometric options: off by default (images unchanged); the colour jitter keeps the
    coverage (alpha) and changes the hue; blur, noise and JPEG each change the image."""
    import numpy as np

    from nvsm.data.synth import SynthConfig, degrade, jitter_body_colour

    rng = np.random.default_rng(0)
    rgba = np.zeros((16, 24, 4), np.uint8)
    rgba[4:12, 6:18] = (200, 40, 40, 255)  # a red body
    rgba[3, 6:18] = (100, 20, 20, 128)  # a half-covered edge (premultiplied)
    assert jitter_body_colour(rgba, 0.0, rng) is rgba
    out = jitter_body_colour(rgba, 0.5, np.random.default_rng(3))
    assert np.array_equal(out[..., 3], rgba[..., 3]) and not np.array_equal(out[4:12, 6:18, :3], rgba[4:12, 6:18, :3])
    assert np.all(out[rgba[..., 3] == 0, :3] == 0)  # nothing appears outside the object
    img = np.random.default_rng(1).integers(0, 256, (16, 24, 3)).astype(np.uint8)
    assert np.array_equal(degrade(img, SynthConfig(), rng), img)
    for kw in (dict(blur_max=2.0), dict(noise_max=10.0), dict(jpeg_quality_min=20)):
        d = degrade(img, SynthConfig(**kw), np.random.default_rng(2))
        assert d.shape == img.shape and d.dtype == np.uint8 and not np.array_equal(d, img), kw
