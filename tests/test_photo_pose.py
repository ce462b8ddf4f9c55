"""One object in one photo (nvsm.photo_pose): the checked box and image, and how a pose estimated
in the normalised crop becomes the photo's (distance scaled by the crop's assumption, rotation
about the box's ray, translation along it), with answers worked out by hand. A whole prediction
through a model is in ``test_api.py``."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from PIL import Image

from nvsm.geometry import CV_FROM_PASCAL_CAMERA, camera_rotation_to_viewpoint
from nvsm.photo_pose import MIN_BOX_SIDE, PreparedCrop, as_pil, check_box


def test_check_box_clips_to_the_image_and_refuses_what_shows_no_pose():
    assert check_box(None, (64, 48)) == (0.0, 0.0, 64.0, 48.0)
    assert check_box([-5, 10, 30, 90], (64, 48)) == (0.0, 10.0, 30.0, 48.0)
    assert check_box((1, 2, 1 + MIN_BOX_SIDE, 2 + MIN_BOX_SIDE), (64, 48)) == (1.0, 2.0, 9.0, 10.0)
    refusals = [
        ([0, 0, 7.9, 30], "shorter side under 8 pixels"),
        ([60, 0, 90, 30], "shorter side under 8 pixels"),  # 4 pixels wide once clipped
        ([100, 0, 120, 30], "lies outside the 64x48 photo"),
        ([10, 10, 5, 30], "needs x1 > x0 and y1 > y0"),
        ([0, 0, float("inf"), 30], "4 finite numbers"),
        ([0, 0, 10], "4 finite numbers"),
        (["a", 0, 10, 10], r"expected \(x0, y0, x1, y1\)"),
    ]
    for box, message in refusals:
        with pytest.raises(ValueError, match=message):
            check_box(box, (64, 48))
    with pytest.raises(ValueError, match="image: 7x48 pixels: shorter side under 8"):
        check_box(None, (7, 48))


def test_as_pil_takes_images_arrays_and_files(tmp_path):
    rgba = Image.new("RGBA", (3, 2), (1, 2, 3, 4))
    assert as_pil(rgba).mode == "RGB" and as_pil(rgba).getpixel((0, 0)) == (1, 2, 3)
    grey = np.full((2, 3), 7, np.uint8)
    assert as_pil(grey).size == (3, 2) and as_pil(grey).getpixel((2, 1)) == (7, 7, 7)
    Image.new("RGB", (5, 4), (9, 8, 7)).save(tmp_path / "a.png")
    assert as_pil(tmp_path / "a.png").getpixel((4, 3)) == (9, 8, 7)
    assert as_pil(str(tmp_path / "a.png")).size == (5, 4)
    with pytest.raises(ValueError, match=r"expected an \(H, W, 3\) uint8 array, got float32"):
        as_pil(np.zeros((2, 2, 3), np.float32))
    with pytest.raises(ValueError, match="uint8"):
        as_pil(np.zeros((2, 2, 4), np.uint8))
    with pytest.raises(TypeError, match="got list"):
        as_pil([[0]])
    (tmp_path / "bad.png").write_bytes(b"no image")
    with pytest.raises(ValueError, match="bad.png"):
        as_pil(tmp_path / "bad.png")


def crop(box, focal=500.0, distance=12.0, size=(200, 300)) -> PreparedCrop:
    return PreparedCrop(None, SimpleNamespace(scale=0.5), tuple(map(float, box)), focal, distance, size)


def test_a_box_at_the_image_centre_keeps_the_crops_viewpoint():
    p = crop((100, 50, 200, 150)).prediction(torch.tensor([1.0, 0.2, -0.1, 10.0]), 0.7, False)
    # the ray through the centre is the optical axis: the viewpoint is the photo's, unchanged
    np.testing.assert_allclose(p.ray, [0.0, 0.0, -1.0])
    assert (p.azimuth, p.elevation, p.theta) == pytest.approx((1.0, 0.2, -0.1))
    # the crop assumed the object at 12 when it was at the canonical 5; the crop found 10: 24 in the photo
    assert p.crop_distance == 10.0 and p.distance == pytest.approx(24.0)
    np.testing.assert_allclose(p.translation, [0.0, 0.0, -24.0])
    back, _ = camera_rotation_to_viewpoint(p.rotation, [0.0, 0.0, -1.0])
    np.testing.assert_allclose(back.numpy(), [1.0, 0.2, -0.1], atol=1e-9)
    np.testing.assert_allclose(p.rotation_opencv, CV_FROM_PASCAL_CAMERA @ p.rotation)
    assert (p.camera.focal, p.crop_scale, p.confidence, p.failed) == (500.0, 0.5, 0.7, False)


def test_an_off_centre_box_puts_the_object_on_its_ray():
    # image 300 wide, 200 high (principal point (150, 100)); the box centre (400, 100): 250 right
    p = crop((350, 50, 450, 150)).prediction(torch.tensor([0.0, 0.0, 0.0, 5.0]), 0.5, True)
    ray = np.array([250 / 500, 0.0, -1.0])
    np.testing.assert_allclose(p.ray, ray / np.linalg.norm(ray))
    np.testing.assert_allclose(p.translation, 12.0 * ray / np.linalg.norm(ray))
    assert np.isclose(math.atan2(p.translation[0], -p.translation[2]), math.atan(0.5))
    # the viewpoint is relative to that ray (read back along it)
    back, _ = camera_rotation_to_viewpoint(p.rotation, ray)
    np.testing.assert_allclose(back.numpy(), [0.0, 0.0, 0.0], atol=1e-9)
    centred = crop((100, 50, 200, 150)).prediction(torch.tensor([0.0, 0.0, 0.0, 5.0]), 0.5, True).rotation
    turn = p.rotation @ centred.T  # takes the optical axis onto the ray, about the camera's y axis
    np.testing.assert_allclose(turn @ [0.0, 0.0, -1.0], ray / np.linalg.norm(ray), atol=1e-9)
    np.testing.assert_allclose(turn[1], [0.0, 1.0, 0.0], atol=1e-9)


def test_to_dict_is_in_degrees_and_names_the_detector_only_when_there_was_one():
    p = crop((100, 50, 200, 150)).prediction(torch.tensor([math.pi / 2, 0.0, 0.0, 5.0]), 0.7, False)
    d = p.to_dict()
    assert d["azimuth_deg"] == pytest.approx(90.0) and d["box"] == [100.0, 50.0, 200.0, 150.0]
    assert d["image_size"] == [200, 300] and np.array(d["rotation"]).shape == (3, 3)
    assert "detector_score" not in d
    p.score, p.label = 0.9, "car"
    assert p.to_dict()["detector_score"] == 0.9 and p.to_dict()["detector_label"] == "car"


@pytest.mark.parametrize("category", ["car", "bus", "aeroplane", "boat", "bicycle", "motorbike"])
def test_a_tall_box_fits_the_crop_by_its_height(category):
    """A box far taller than the crop (a van: height/width 3 and 6.7, a car crop's is 0.38) is scaled
    by its limiting side, its height, to the category's reference height: the whole drawn box lies
    inside the crop, centred, with a margin, as :meth:`nvsm.api.LoadedRun.prepare` cuts it at scale 0.5."""
    from nvsm.api import LoadedRun
    from nvsm.data.format import crop_size
    from nvsm.data.photos import reference_box

    ref_w, ref_h = reference_box(category, 0.5)
    run = SimpleNamespace(category=category, crop_scale=0.5, reference_box=(ref_w, ref_h))
    h, w = crop_size(category, 0.5)
    for bw, bh in ((100, 300), (60, 400)):
        img = np.zeros((700, 900, 3), np.uint8)
        img[150 : 150 + bh, 300 : 300 + bw] = 255
        prepared = LoadedRun.prepare(run, img, (300, 150, 300 + bw, 150 + bh), focal=800.0)
        white = np.asarray(prepared.crop)[..., 0] > 127
        assert white.shape == (h, w)
        rows, cols = np.nonzero(white)
        assert rows.min() >= 1 and rows.max() <= h - 2 and cols.min() >= 1 and cols.max() <= w - 2  # inside
        assert abs((rows.max() + 1 - rows.min()) - ref_h) <= 1.5 and ref_h < h  # height -> the reference's
        assert abs((cols.max() + 1 - cols.min()) - ref_h * bw / bh) <= 1.5  # the aspect kept
        assert abs((rows.min() + rows.max() + 1) / 2 - h / 2) <= 1  # centred
        assert abs((cols.min() + cols.max() + 1) / 2 - w / 2) <= 1
        assert prepared.info.scale == pytest.approx(ref_h / bh)


def test_a_category_without_a_default_cuboid_matches_boxes_to_the_models_cuboid():
    """A chair run (no default cuboid in :data:`nvsm.mesh.CATEGORY_DIMENSIONS`) cuts photo crops with
    the reference box of its model's own cuboid; a car run keeps the category's default cuboid."""
    from nvsm.api import LoadedRun
    from nvsm.data.format import crop_size
    from nvsm.data.photos import reference_box

    own = ((-0.4, 0.4), (-0.5, 0.5), (-0.4, 0.4))

    def stand_in(category):
        model = SimpleNamespace(config=SimpleNamespace(cuboid_ranges=own))
        return SimpleNamespace(category=category, crop_scale=0.5, model=model, _reference=None)

    with pytest.raises(ValueError, match="no default cuboid for 'chair'"):
        reference_box("chair", 0.5)
    chair = stand_in("chair")
    assert LoadedRun.reference_box.fget(chair) == reference_box("chair", 0.5, ranges=own)
    assert LoadedRun.reference_box.fget(stand_in("car")) == reference_box("car", 0.5)
    chair.reference_box = LoadedRun.reference_box.fget(chair)
    prepared = LoadedRun.prepare(chair, np.zeros((400, 500, 3), np.uint8), (200, 100, 300, 300), focal=800.0)
    assert np.asarray(prepared.crop).shape[:2] == crop_size("chair", 0.5)
