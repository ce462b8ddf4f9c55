"""KITTI conversion: known answers on a tiny KITTI-format folder the tests write (runs everywhere), and
the same exactness checks on the real sample frames (skipped when ``$NVSM_SHARED`` has none).

The written folder has four frames in KITTI's layout (``image_2/*.png``, ``label_2/*.txt``,
``calib/*.txt``) with cars placed by hand, each given by its box centre ``c`` in camera 2's frame, so
that the answers are known without the converter: a car straight ahead facing away is seen from
behind (azimuth pi) at elevation 0 with no roll; a car below the optical axis facing the camera is
seen from the front (azimuth 0) from above (elevation atan(c_y / c_z)), still with no roll; a car to
the right facing right shows its front on the right of the crop. Labels' 2D boxes are the extent of
their 3D boxes projected with P2, and the images paint each box in its car's colour, so that the
crops can be checked against the record's box."""

from __future__ import annotations

import logging
import math
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from scipy.spatial.transform import Rotation

from common import shared_data
from nvsm.data.format import Dataset, DatasetError, crop_size
from nvsm.data.kitti import convert_kitti, look_at_rotation, read_labels, read_p2, split_frames
from nvsm.geometry import Camera, make_poses, project_points

SAMPLE = (
    Path(os.environ["NVSM_KITTI_SAMPLE"]) if "NVSM_KITTI_SAMPLE" in os.environ else shared_data("data", "kitti_sample")
)

SCALE = 0.5
MIN_SIDE = 15  # the sample's cars are small; the default (100) keeps only one of them
MPU = 4.0


def devkit_corners(lab: dict) -> np.ndarray:
    """KITTI devkit's 3D box corners (rectified camera frame), written independently of nvsm."""
    h, w, length = lab["dimensions"]
    ry = lab["rotation_y"]
    x = [length / 2, length / 2, -length / 2, -length / 2, length / 2, length / 2, -length / 2, -length / 2]
    y = [0, 0, 0, 0, -h, -h, -h, -h]
    z = [w / 2, -w / 2, -w / 2, w / 2, w / 2, -w / 2, -w / 2, w / 2]
    R = np.array([[math.cos(ry), 0, math.sin(ry)], [0, 1, 0], [-math.sin(ry), 0, math.cos(ry)]])
    return (R @ np.array([x, y, z])).T + np.array(lab["location"])


def p2_project(p2: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Project with P2 into nvsm pixel coordinates (KITTI pixel centres are integers: +0.5)."""
    ph = (p2 @ np.c_[X, np.ones(len(X))].T).T
    return ph[:, :2] / ph[:, 2:] + 0.5


def object_box(lab: dict) -> np.ndarray:
    """The car's box in the PASCAL3D+ object frame (z up, front -y), object units."""
    h, w, length = lab["dimensions"]
    signs = [(sx, sy, sz) for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]
    return np.array([[sx * w / 2, sy * length / 2, sz * h / 2] for sx, sy, sz in signs]) / MPU


def iou(a, b) -> float:
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    return inter / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter)


def extent(uv: np.ndarray) -> list[float]:
    return [*uv.min(0), *uv.max(0)]


def box_centre_in_camera_2(lab: dict, p2: np.ndarray) -> np.ndarray:
    """``c``: the 3D box centre in camera 2's frame (``P2 = K [I | t]``)."""
    return np.array(lab["location"]) - [0, lab["dimensions"][0] / 2, 0] + np.linalg.solve(p2[:, :3], p2[:, 3])


def records(ds: Dataset):
    return [(s, r) for s in ds.splits("car") for r in ds.split("car", s)]


# ---------------------------------------------------------------- the written KITTI folder

K = np.array([[700.0, 0.0, 600.0], [0.0, 700.0, 180.0], [0.0, 0.0, 1.0]])
T2 = np.array([0.06, -0.0005, 0.004])  # camera 2's offset from the rectified frame (KITTI's are alike)
P2 = np.c_[K, K @ T2]
IMAGE_SIZE = (1242, 375)  # (W, H), KITTI's
BACKGROUND = (90, 90, 90)
DIMS = (1.5, 1.6, 3.9)  # h, w, l metres
# frame -> objects: (type, truncated, occluded, box centre c in camera 2's frame, rotation_y, colour)
FRAMES = {
    "000000": [
        ("Pedestrian", 0.0, 0, (2.0, 0.2, 9.0), 0.0, None),
        ("Car", 0.0, 0, (0.0, 0.0, 15.0), -math.pi / 2, (220, 30, 30)),  # ahead, facing away
        ("DontCare", -1, -1, None, -10, None),
    ],
    "000001": [("Car", 0.0, 1, (0.0, 1.5, 15.0), math.pi / 2, (30, 200, 30))],  # below the axis, facing us
    "000002": [
        ("Car", 0.0, 2, (4.0, 0.8, 15.0), -0.7, (30, 30, 220)),  # to the right, facing right and away
        ("Car", 0.5, 0, (-3.0, 0.5, 12.0), 0.3, None),  # truncated
        ("Car", 0.0, 3, (-1.0, 0.5, 15.0), 0.0, None),  # occlusion unknown
        ("Car", 0.0, 0, (-8.0, 0.5, 80.0), 0.0, None),
    ],  # 2D box under 15 px
    "000003": [("Cyclist", 0.0, 0, (1.0, 0.3, 7.0), 1.0, None)],  # no car
}
KEPT = {"000000_1": "000000", "000001_0": "000001", "000002_0": "000002"}


def label_line(kind, truncated, occluded, c, ry) -> tuple[str, list[float] | None]:
    """A KITTI label line for a box centred at ``c`` (camera 2), and its 2D box (KITTI pixel coordinates)."""
    if c is None:
        return f"{kind} -1 -1 -10 5.00 229.89 214.12 367.61 -1 -1 -1 -1000 -1000 -1000 -10", None
    h, w, length = DIMS
    location = np.array(c) - T2 + [0, h / 2, 0]
    corners = devkit_corners({"dimensions": DIMS, "rotation_y": ry, "location": location.tolist()})
    box = extent(p2_project(P2, corners) - 0.5)
    alpha = ry - math.atan2(c[0], c[2])
    vals = [truncated, occluded, alpha, *box, h, w, length, *location, ry]
    return kind + " " + " ".join(repr(float(v)) if isinstance(v, float) else str(v) for v in vals), box  # exact


def write_kitti(root: Path) -> dict[str, list[float]]:
    """Write the folder; return the 2D box (KITTI pixel coordinates) of each kept car by id."""
    boxes = {}
    for d in ("image_2", "label_2", "calib"):
        (root / d).mkdir(parents=True)
    p_rest = "P0: " + " ".join(f"{v:.12e}" for v in np.c_[K, np.zeros(3)].reshape(-1))
    for frame, objects in FRAMES.items():
        img = np.empty((IMAGE_SIZE[1], IMAGE_SIZE[0], 3), np.uint8)
        img[:] = BACKGROUND
        lines = []
        for k, (kind, trunc, occ, c, ry, colour) in enumerate(objects):
            line, box = label_line(kind, trunc, occ, c, ry)
            lines.append(line)
            if colour is not None:
                boxes[f"{frame}_{k}"] = box
                x0, y0, x1, y1 = box  # pixels whose centres (integers in KITTI's coordinates) lie in the box
                img[math.ceil(y0) : math.floor(y1) + 1, math.ceil(x0) : math.floor(x1) + 1] = colour
        (root / "label_2" / f"{frame}.txt").write_text("\n".join(lines) + "\n")
        Image.fromarray(img).save(root / "image_2" / f"{frame}.png")
        (root / "calib" / f"{frame}.txt").write_text(
            "\n".join(
                [
                    p_rest,
                    p_rest.replace("P0", "P1"),
                    "P2: " + " ".join(f"{v:.12e}" for v in P2.reshape(-1)),
                    p_rest.replace("P0", "P3"),
                    "R0_rect: 1 0 0 0 1 0 0 0 1",
                    "Tr_velo_to_cam: 0 -1 0 0 0 0 -1 0 1 0 0 0",
                ]
            )
            + "\n"
        )
    return boxes


@pytest.fixture(scope="module")
def written(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("kitti_written") / "kitti"
    write_kitti(root)
    return root


@pytest.fixture(scope="module")
def written_ds(written, tmp_path_factory) -> Dataset:
    """The written folder converted at scale 0.25 (min side 15 px, truncation 0.2: the default)."""
    out = tmp_path_factory.mktemp("kw") / "k"
    return Dataset(convert_kitti(written, out, scale=0.25, min_box_side=MIN_SIDE, progress=False))


def wrapped(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def test_written_filters_ids_and_counts(written_ds):
    ds = written_ds
    assert sorted(r.id for _, r in records(ds)) == sorted(KEPT)  # every kept car; line index in the id
    counts = ds.meta["generator"]["counts"]
    assert counts == {"cars": 6, "kept": 3, "truncated": 1, "occlusion_unknown": 1, "small": 1, "skipped_errors": 0}
    frames = ds.meta["generator"]["frames"]
    assert frames == split_frames(list(FRAMES), 0.25, 0) and len(frames["test"]) == 1  # all labelled frames split
    h, w = crop_size("car", 0.25)
    for split, r in records(ds):
        assert KEPT[r.id] in frames[split]
        assert r.source == "kitti" and r.instance == r.id and r.category == "car"
        assert r.occlusion_level == {"000000_1": 0, "000001_0": 1, "000002_0": 2}[r.id] == r.extra["label"]["occluded"]
        assert (r.height, r.width, r.principal, r.distance, r.focal) == (h, w, [w / 2, h / 2], 5.0, 750.0)


def test_written_known_poses(written_ds):
    recs = {r.id: r for _, r in records(written_ds)}
    ahead, below, right = recs["000000_1"], recs["000001_0"], recs["000002_0"]
    # straight ahead, facing away: seen from behind, level, no roll, on the optical axis
    assert abs(wrapped(ahead.azimuth - math.pi)) < 1e-9 and abs(ahead.elevation) < 1e-9 and abs(ahead.theta) < 1e-9
    assert ahead.extra["source_distance"] == pytest.approx(15.0 / MPU)
    assert ahead.extra["distance_m"] == pytest.approx(15.0)
    assert ahead.extra["off_axis_deg"] == pytest.approx(0.0, abs=1e-6)
    assert ahead.extra["stretch_radial"] == pytest.approx(1.0)
    # the crop is centred on the projection of the box centre (KITTI pixel (600, 180): nvsm's (600.5, 180.5))
    assert ahead.extra["source_principal"] == pytest.approx([600.5, 180.5])
    # NeMo's normalisation: scale (3000 / 5) * distance / focal, times the crop scale
    assert ahead.extra["crop_scale"] == pytest.approx(600 * 15.0 / MPU / 700 * 0.25)
    # below the optical axis (1.5 m down, 15 m ahead), facing the camera: the front, from atan(0.1) above, no roll
    assert abs(wrapped(below.azimuth)) < 1e-9 and below.elevation == pytest.approx(math.atan(0.1), abs=1e-9)
    assert abs(below.theta) < 1e-9 and below.extra["source_distance"] == pytest.approx(math.hypot(1.5, 15.0) / MPU)
    assert below.extra["off_axis_deg"] == pytest.approx(math.degrees(math.atan(0.1)))
    # to the right, facing right and away: NeMo's azimuth formula, its front drawn right of its centre, a small roll
    c = np.array([4.0, 0.8, 15.0])
    assert abs(wrapped(right.azimuth - (-0.7 + math.pi + math.atan2(c[2], c[0])))) < 1e-9
    assert right.elevation == pytest.approx(math.asin(0.8 / np.linalg.norm(c)), abs=1e-9)
    phi = math.acos(15.0 / np.linalg.norm(c))
    assert right.extra["off_axis_deg"] == pytest.approx(math.degrees(phi))
    assert right.extra["stretch_radial"] == pytest.approx(1 / math.cos(phi) ** 2)
    assert right.extra["stretch_tangential"] == pytest.approx(1 / math.cos(phi))
    assert 1e-4 < abs(right.theta) < math.radians(2.0)
    for r, front_right in ((right, True), (ahead, None)):
        cam = Camera(r.focal, (r.height, r.width), r.principal)
        uv, _ = project_points(
            torch.tensor([[0.0, 0.0, 0.0], [0.0, -0.5, 0.0]], dtype=torch.float64),
            make_poses(*r.pose, dtype=torch.float64),
            cam,
        )
        du = float(uv[0, 1, 0] - uv[0, 0, 0])
        if front_right:
            assert du > 20  # the car's front (-y of the object frame) is to the right of its centre
        else:
            assert abs(du) < 1e-6  # seen from behind: the front is straight behind the centre


def test_written_crops_show_the_box(written_ds):
    """The painted 2D box lands on the record's box in the crop (the crop's map, measured on pixels)."""
    colours = {"000000_1": (220, 30, 30), "000001_0": (30, 200, 30), "000002_0": (30, 30, 220)}
    boxes = {f"{frame}_{k}": label_line(*o[:5])[1] for frame, objs in FRAMES.items() for k, o in enumerate(objs)}
    for split, r in records(written_ds):
        want = (np.array(boxes[r.id]).reshape(2, 2) + 0.5 - r.extra["source_principal"]) * r.extra["crop_scale"]
        assert np.allclose(r.bbox, (want + [r.width / 2, r.height / 2]).reshape(-1))
        crop = np.asarray(written_ds.split("car", split).load_image(r)).astype(int)
        car = (np.abs(crop - colours[r.id]) < 40).all(-1)
        ys, xs = np.nonzero(car)
        assert 0 < r.bbox[0] < r.bbox[2] < r.width  # the box's width is in the crop; its height may be clipped
        x0, y0, x1, y1 = max(0.0, r.bbox[0]), max(0.0, r.bbox[1]), min(r.width, r.bbox[2]), min(r.height, r.bbox[3])
        assert abs(xs.min() - x0) <= 1.5 and abs(xs.max() + 1 - x1) <= 1.5, (r.id, xs.min(), xs.max(), r.bbox)
        assert abs(ys.min() - y0) <= 1.5 and abs(ys.max() + 1 - y1) <= 1.5, (r.id, ys.min(), ys.max(), r.bbox)
        inner = car[math.ceil(y0) + 1 : math.floor(y1) - 1, math.ceil(x0) + 1 : math.floor(x1) - 1]
        assert inner.mean() > 0.98


def test_written_min_side_and_truncation(written, tmp_path):
    ds = Dataset(convert_kitti(written, tmp_path / "k", scale=0.25, min_box_side=5, max_truncation=0.6, progress=False))
    # a lower side keeps the far car, a higher truncation the truncated one; the unknown occlusion stays out
    assert sorted(r.id for _, r in records(ds)) == sorted([*KEPT, "000002_1", "000002_3"])
    assert ds.meta["generator"]["counts"]["occlusion_unknown"] == 1
    # NeMo's default minimum side (100 px) keeps none of these cars (at 15 m and more: under 80 px)
    with pytest.raises(DatasetError, match="no car passed the filters"):
        convert_kitti(written, tmp_path / "d", scale=0.25, progress=False)


@pytest.fixture
def written_copy(written, tmp_path) -> Path:
    return Path(shutil.copytree(written, tmp_path / "kitti"))


def test_bad_label_line(written_copy, tmp_path, caplog):
    lp = written_copy / "label_2/000001.txt"
    lp.write_text(lp.read_text().rstrip("\n") + "\nCar 0.00 0 1.0 1 2 3 4 1.5 1.6 4.0 1.0 1.7\n")
    n = len(lp.read_text().splitlines())
    assert n == 2
    with pytest.raises(DatasetError, match=f"000001.txt, line {n}: expected 15 fields"):
        read_labels(lp)
    out = tmp_path / "out"
    with pytest.raises(DatasetError, match=f"000001.txt, line {n}"):
        convert_kitti(written_copy, out, scale=0.25, min_box_side=MIN_SIDE, progress=False)
    assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".out")]
    with caplog.at_level(logging.WARNING, logger="nvsm.data"):
        convert_kitti(written_copy, out, scale=0.25, min_box_side=MIN_SIDE, on_error="skip", progress=False)
    assert any(f"000001.txt, line {n}" in m for m in caplog.messages)
    ds = Dataset(out)
    assert sorted(r.id for s, r in records(ds)) == sorted(KEPT)  # only the bad line was dropped
    assert ds.meta["generator"]["counts"]["skipped_errors"] == 1
    lp.write_text("Car 0.00 0 x 614 181 727 284 1.57 1.73 4.15 1.00 1.75 13.22 1.62\n")
    with pytest.raises(DatasetError, match="000001.txt, line 1: not a number"):
        read_labels(lp)
    lp.write_text("Car 0.00 0 1 614 181 727 284 1.57 1.73 4.15 1.00 1.75 nan 1.62\n")
    with pytest.raises(DatasetError, match="000001.txt, line 1: non-finite"):
        read_labels(lp)


@pytest.mark.parametrize("missing", ["image_2/000002.png", "calib/000002.txt"])
def test_missing_image_or_calib(written_copy, tmp_path, caplog, missing):
    (written_copy / missing).unlink()
    out = tmp_path / "out"
    with pytest.raises(DatasetError, match=Path(missing).name):
        convert_kitti(written_copy, out, scale=0.25, min_box_side=MIN_SIDE, progress=False)
    assert not out.exists()
    with caplog.at_level(logging.WARNING, logger="nvsm.data"):
        convert_kitti(written_copy, out, scale=0.25, min_box_side=MIN_SIDE, on_error="skip", progress=False)
    assert any(Path(missing).name in m for m in caplog.messages)
    assert sorted(r.id for s, r in records(Dataset(out))) == ["000000_1", "000001_0"]


def test_folder_refusals(written_copy, tmp_path):
    with pytest.raises(DatasetError, match="label_2: not found; is .* a KITTI object folder"):
        convert_kitti(tmp_path / "nowhere", tmp_path / "o", progress=False)
    with pytest.raises(DatasetError, match="no car passed the filters; nothing written"):
        convert_kitti(written_copy, tmp_path / "o", min_box_side=1000, progress=False)
    assert not (tmp_path / "o").exists()
    with pytest.raises(ValueError, match="scale and metres_per_unit must be positive"):
        convert_kitti(written_copy, tmp_path / "o", scale=0, progress=False)
    with pytest.raises(ValueError, match="on_error"):
        convert_kitti(written_copy, tmp_path / "o", on_error="ignore", progress=False)
    (tmp_path / "o").mkdir()
    with pytest.raises(FileExistsError, match="--overwrite"):
        convert_kitti(written_copy, tmp_path / "o", progress=False)
    for p in (written_copy / "label_2").glob("*.txt"):
        p.unlink()
    with pytest.raises(DatasetError, match="no label files"):
        convert_kitti(written_copy, tmp_path / "o2", progress=False)


def test_bad_calib(tmp_path):
    p = tmp_path / "c.txt"
    p.write_text("P0: 1 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(DatasetError, match="no P2"):
        read_p2(p)
    p.write_text("P2: 1 0 0 0 0 1 0 0 0 0 1\n")
    with pytest.raises(DatasetError, match="c.txt, line 1: P2 needs 12"):
        read_p2(p)
    p.write_text("P2: 700 0 600 0 0 700 180 0 0.1 0 1 0\n")
    with pytest.raises(DatasetError, match="c.txt, line 1: P2 is not a rectified projection"):
        read_p2(p)
    p.write_text("P2: 700 0 600 x 0 700 180 0 0 0 1 0\n")
    with pytest.raises(DatasetError, match="c.txt, line 1: P2 has a non-number"):
        read_p2(p)
    with pytest.raises(DatasetError, match="nope.txt: calibration file not found"):
        read_p2(tmp_path / "nope.txt")
    p.write_text("P2: " + " ".join(map(str, P2.reshape(-1))) + "\n")
    assert np.allclose(read_p2(p), P2)


def test_split_frames():
    frames = [f"{i:06d}" for i in range(20)]
    a = split_frames(frames, 0.25, 3)
    assert a == split_frames(list(reversed(frames)), 0.25, 3) and len(a["test"]) == 5
    assert not set(a["train"]) & set(a["test"]) and sorted(a["train"] + a["test"]) == frames
    assert any(split_frames(frames, 0.25, s) != a for s in range(4, 8))
    assert split_frames(frames, 0.0, 0)["test"] == []
    assert len(split_frames(frames[:2], 0.01, 0)["test"]) == 1 and len(split_frames(frames[:2], 0.9, 0)["test"]) == 1
    with pytest.raises(ValueError, match="test_fraction"):
        split_frames(frames, 1.0, 0)


def test_virtual_camera_stretch():
    """The map from the virtual camera's image to the real one, at the crop centre, is symmetric
    (no rotation) with singular values 1/cos^2(phi) and 1/cos(phi)."""
    f = 707.0
    K = np.array([[f, 0, 600.0], [0, f, 180.0], [0, 0, 1]])
    for c in ([-15.7, 1.4, 38.3], [1.0, 0.97, 13.2], [9.0, 1.6, 12.0]):
        c = np.array(c)
        V = look_at_rotation(c)

        def real(du, dv, V=V):
            p = K @ V.T @ np.array([du, dv, f])
            return p[:2] / p[2]

        e = 1e-4
        J = np.stack([(real(e, 0) - real(0, 0)) / e, (real(0, e) - real(0, 0)) / e], 1)
        phi = math.acos(c[2] / np.linalg.norm(c))
        assert abs(J[0, 1] - J[1, 0]) < 1e-5
        assert np.allclose(np.linalg.svd(J)[1], [1 / math.cos(phi) ** 2, 1 / math.cos(phi)], atol=1e-4)
    assert np.allclose(look_at_rotation(np.array([0.0, 0.0, 3.0])), np.eye(3))
    with pytest.raises(ValueError, match="backwards"):
        look_at_rotation(np.array([0.0, 0.0, -1.0]))


# ---------------------------------------------------------------- both: the written folder and the real sample


@pytest.fixture(scope="module")
def sample() -> Path:
    if SAMPLE is None or not (SAMPLE / "label_2").is_dir():
        where = SAMPLE or "$NVSM_SHARED/data/kitti_sample"
        pytest.skip(f"KITTI sample not found at {where} (set NVSM_SHARED or NVSM_KITTI_SAMPLE)")
    return SAMPLE


@pytest.fixture(scope="module")
def sample_ds(sample, tmp_path_factory) -> Dataset:
    out = convert_kitti(
        sample,
        tmp_path_factory.mktemp("kitti") / "k",
        scale=SCALE,
        min_box_side=MIN_SIDE,
        metres_per_unit=MPU,
        progress=False,
    )
    return Dataset(out)


@pytest.fixture(params=["written", "sample"])
def converted(request) -> tuple[Path, Dataset]:
    """``(KITTI root, its conversion)`` for the written folder and for the real sample."""
    if request.param == "written":
        return request.getfixturevalue("written"), request.getfixturevalue("written_ds")
    return request.getfixturevalue("sample"), request.getfixturevalue("sample_ds")


def test_pose_is_exact_through_the_virtual_camera(converted):
    """The record's angles and distance reproduce the labelled 3D box exactly: project the object
    box with the pose into the virtual camera (focal f, principal 0), turn the rays back into camera 2
    (inverse of the smallest rotation onto the box centre) and project with P2's K."""
    root, ds = converted
    n = 0
    for _, r in records(ds):
        lab = r.extra["label"]
        p2 = read_p2(root / "calib" / f"{lab['frame']}.txt")
        K = p2[:, :3]
        c = box_centre_in_camera_2(lab, p2)
        z = np.array([0.0, 0.0, 1.0])
        axis = np.cross(c / np.linalg.norm(c), z)
        if np.linalg.norm(axis) < 1e-12:  # on the optical axis: no rotation
            V = np.eye(3)
        else:
            V = Rotation.from_rotvec(axis / np.linalg.norm(axis) * math.acos(c[2] / np.linalg.norm(c))).as_matrix()
        assert np.allclose(V @ c / np.linalg.norm(c), z) and np.allclose(look_at_rotation(c), V)
        f = float(K[0, 0])
        d_true = np.linalg.norm(c) / MPU
        assert math.isclose(r.extra["source_distance"], d_true, rel_tol=1e-9)
        uv, _ = project_points(
            torch.tensor(object_box(lab)),
            make_poses(*r.pose[:3], d_true, dtype=torch.float64),
            Camera(f, (10, 10), (0.0, 0.0)),
        )
        rays = np.c_[uv[0].numpy() / f, np.ones(8)]  # virtual camera, KITTI axes (x right, y down, z forward)
        real = (K @ (V.T @ rays.T)).T
        got = real[:, :2] / real[:, 2:] + 0.5
        want = p2_project(p2, devkit_corners(lab))
        # the corner order differs; compare as sets
        d = np.linalg.norm(got[:, None] - want[None], axis=-1)
        assert d.min(1).max() < 1e-6 and d.min(0).max() < 1e-6, r.id
        n += 1
    assert n >= 3


def test_elevation_azimuth_theta(converted):
    root, ds = converted
    for _, r in records(ds):
        lab = r.extra["label"]
        c = box_centre_in_camera_2(lab, read_p2(root / "calib" / f"{lab['frame']}.txt"))
        # the camera is above every car (KITTI's is ~1.65 m above the road): elevation >= 0
        assert r.elevation >= -1e-12 and math.isclose(r.elevation, math.asin(c[1] / np.linalg.norm(c)), abs_tol=1e-9)
        # NeMo's azimuth formula (wrapped), which is exact
        want = (lab["rotation_y"] + math.pi + math.atan2(c[2], c[0])) % (2 * math.pi)
        assert abs(wrapped(r.azimuth - want)) < 1e-9
        assert abs(r.theta) < math.radians(1.0)  # the virtual camera's small roll


def test_record_pose_lands_on_the_crop_bbox(converted):
    """The key test: the object box projected with the record's pose, distance 5 and crop camera
    covers the labelled 2D box mapped into the crop.

    Tolerance: the crop is cut from the real image, which around the crop centre is the virtual
    camera's image stretched by 1/cos^2(phi) radially and 1/cos(phi) tangentially (phi = off-axis
    angle, up to 22 deg here: area ratio ~1.26, IoU ~0.8 from this alone), and rendering at distance 5
    instead of the true |c|/4 changes the perspective (IoU ~0.88 for the near car of 000003). The
    observed IoUs are 0.82-0.91 on the sample, so 0.75 leaves a margin; the exact reprojection of the
    3D box into the crop agrees with the labelled box to > 0.9 (KITTI's own consistency)."""
    root, ds = converted
    for _, r in records(ds):
        lab = r.extra["label"]
        p2 = read_p2(root / "calib" / f"{lab['frame']}.txt")
        cam = Camera(r.focal, (r.height, r.width), r.principal)
        uv, _ = project_points(torch.tensor(object_box(lab)), make_poses(*r.pose, dtype=torch.float64), cam)
        pred = extent(uv[0].numpy())
        centre = [r.width / 2, r.height / 2]
        exact = (p2_project(p2, devkit_corners(lab)) - r.extra["source_principal"]) * r.extra["crop_scale"] + centre
        assert iou(extent(exact), r.bbox) > 0.9, r.id
        phi = math.radians(r.extra["off_axis_deg"])
        assert math.isclose(r.extra["stretch_radial"], 1 / math.cos(phi) ** 2)
        assert iou(pred, r.bbox) > 0.75, (r.id, iou(pred, r.bbox))
        # the mapped box: the label's box (+0.5 px convention) through the crop's affine map
        box = np.array(lab["bbox"]).reshape(2, 2)
        want = (box + 0.5 - r.extra["source_principal"]) * r.extra["crop_scale"] + centre
        assert np.allclose(r.bbox, want.reshape(-1))
        # the box centre is at the crop centre
        c3d = np.array(lab["location"]) - [0, lab["dimensions"][0] / 2, 0]
        c2d = p2_project(p2, c3d[None]) - r.extra["source_principal"]
        assert np.abs(c2d).max() < 1e-9


# ---------------------------------------------------------------- the real sample only


def test_sample_records_filters_and_split(sample_ds):
    recs = records(sample_ds)
    ids = sorted(r.id for _, r in recs)
    assert ids == ["000001_1", "000002_1", "000003_0", "000004_0", "000004_1"]  # every Car of the sample
    h, w = crop_size("car", SCALE)
    for _, r in recs:
        assert r.source == "kitti" and r.instance == r.id and r.occlusion_level == r.extra["label"]["occluded"]
        assert (r.height, r.width) == (h, w) and r.principal == [w / 2, h / 2] and r.distance == 5.0
        assert r.focal == 3000 * SCALE and r.extra["label"]["type"] == "Car"
    frames = sample_ds.meta["generator"]["frames"]
    assert sorted(frames["train"] + frames["test"]) == [f"{i:06d}" for i in range(6)] and len(frames["test"]) == 2
    for split, r in recs:
        assert r.id[:6] in frames[split]  # every car of a frame is in that frame's split
    assert split_frames([f"{i:06d}" for i in range(6)], 0.25, 0) == frames  # seed 0, the default


def test_sample_default_thresholds(sample, tmp_path):
    """NeMo's thresholds (min side 100 px, truncation 0.2) keep only the big car of frame 000003."""
    ds = Dataset(convert_kitti(sample, tmp_path / "k", scale=0.25, progress=False))
    assert [r.id for s, r in records(ds)] == ["000003_0"]


def test_sample_boxes_are_self_consistent(sample):
    """KITTI's own consistency: the 3D box reprojected with P2 covers the labelled 2D box."""
    n = 0
    for lp in sorted((sample / "label_2").glob("*.txt")):
        p2 = read_p2(sample / "calib" / lp.name)
        for lab in read_labels(lp):
            if lab.type != "Car":
                continue
            uv = p2_project(p2, devkit_corners(lab.to_dict()))
            assert iou(extent(uv), [b + 0.5 for b in lab.bbox]) > 0.9, (lp.name, lab.line)
            n += 1
    assert n == 5
