"""KITTI conversion on the real sample frames (skipped when the sample is absent)."""

from __future__ import annotations

import logging
import math
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from nvsm.data.format import Dataset, DatasetError, crop_size
from nvsm.data.kitti import convert_kitti, look_at_rotation, read_labels, read_p2, split_frames
from nvsm.geometry import Camera, make_poses, project_points

SAMPLE = Path(os.environ.get("NVSM_KITTI_SAMPLE", Path(__file__).resolve().parents[3] / "shared/data/kitti_sample"))
pytestmark = pytest.mark.skipif(not (SAMPLE / "label_2").is_dir(), reason=f"KITTI sample not found at {SAMPLE}")

SCALE = 0.5
MIN_SIDE = 15  # the sample's cars are small; the default (100) keeps only one of them
MPU = 4.0


def devkit_corners(lab: dict) -> np.ndarray:
    """KITTI devkit's 3D box corners (rectified camera frame), written independently of nvsm."""
    h, w, l = lab["dimensions"]
    ry = lab["rotation_y"]
    x = [l / 2, l / 2, -l / 2, -l / 2, l / 2, l / 2, -l / 2, -l / 2]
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
    h, w, l = lab["dimensions"]
    return np.array([[sx * w / 2, sy * l / 2, sz * h / 2] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) / MPU


def iou(a, b) -> float:
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    return inter / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter)


def extent(uv: np.ndarray) -> list[float]:
    return [*uv.min(0), *uv.max(0)]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Dataset:
    out = convert_kitti(SAMPLE, tmp_path_factory.mktemp("kitti") / "k", scale=SCALE, min_box_side=MIN_SIDE, metres_per_unit=MPU, progress=False)
    return Dataset(out)


def records(ds: Dataset):
    return [(s, r) for s in ds.splits("car") for r in ds.split("car", s)]


def test_records_filters_and_split(dataset):
    recs = records(dataset)
    ids = sorted(r.id for _, r in recs)
    assert ids == ["000001_1", "000002_1", "000003_0", "000004_0", "000004_1"]  # every Car of the sample
    h, w = crop_size("car", SCALE)
    for _, r in recs:
        assert r.source == "kitti" and r.instance == r.id and r.occlusion_level == r.extra["label"]["occluded"]
        assert (r.height, r.width) == (h, w) and r.principal == [w / 2, h / 2] and r.distance == 5.0 and r.focal == 3000 * SCALE
        assert r.extra["label"]["type"] == "Car" and 0 <= r.azimuth < 2 * math.pi
    frames = dataset.meta["generator"]["frames"]
    assert sorted(frames["train"] + frames["test"]) == [f"{i:06d}" for i in range(6)] and len(frames["test"]) == 2
    for split, r in recs:
        assert r.id[:6] in frames[split]  # every car of a frame is in that frame's split
    assert split_frames([f"{i:06d}" for i in range(6)], 0.25, 0) == frames  # seed 0, the default


def test_default_thresholds(tmp_path):
    """NeMo's thresholds (min side 100 px, truncation 0.2) keep only the big car of frame 000003."""
    ds = Dataset(convert_kitti(SAMPLE, tmp_path / "k", scale=0.25, progress=False))
    assert [r.id for s, r in records(ds)] == ["000003_0"]


def test_kitti_boxes_are_self_consistent():
    """KITTI's own consistency: the 3D box reprojected with P2 covers the labelled 2D box."""
    n = 0
    for lp in sorted((SAMPLE / "label_2").glob("*.txt")):
        p2 = read_p2(SAMPLE / "calib" / lp.name)
        for lab in read_labels(lp):
            if lab.type != "Car":
                continue
            uv = p2_project(p2, devkit_corners(lab.to_dict()))
            assert iou(extent(uv), [b + 0.5 for b in lab.bbox]) > 0.9, (lp.name, lab.line)
            n += 1
    assert n == 5


def test_pose_is_exact_through_the_virtual_camera(dataset):
    """The record's angles and distance reproduce the labelled 3D box exactly: project the object
    box with the pose into the virtual camera (focal f, principal 0), turn the rays back into camera 2
    (inverse of the smallest rotation onto the box centre) and project with P2's K."""
    for _, r in records(dataset):
        lab = r.extra["label"]
        p2 = read_p2(SAMPLE / "calib" / f"{lab['frame']}.txt")
        K, t = p2[:, :3], np.linalg.solve(p2[:, :3], p2[:, 3])
        c = np.array(lab["location"]) - [0, lab["dimensions"][0] / 2, 0] + t
        z = np.array([0.0, 0.0, 1.0])
        axis = np.cross(c / np.linalg.norm(c), z)
        V = Rotation.from_rotvec(axis / np.linalg.norm(axis) * math.acos(c[2] / np.linalg.norm(c))).as_matrix()
        assert np.allclose(V @ c / np.linalg.norm(c), z) and np.allclose(look_at_rotation(c), V)
        f = float(K[0, 0])
        d_true = np.linalg.norm(c) / MPU
        assert math.isclose(r.extra["source_distance"], d_true, rel_tol=1e-9)
        uv, _ = project_points(torch.tensor(object_box(lab)), make_poses(*r.pose[:3], d_true, dtype=torch.float64), Camera(f, (10, 10), (0.0, 0.0)))
        rays = np.c_[uv[0].numpy() / f, np.ones(8)]  # virtual camera, KITTI axes (x right, y down, z forward)
        real = (K @ (V.T @ rays.T)).T
        got = real[:, :2] / real[:, 2:] + 0.5
        want = p2_project(p2, devkit_corners(lab))
        # the corner order differs; compare as sets
        d = np.linalg.norm(got[:, None] - want[None], axis=-1)
        assert d.min(1).max() < 1e-6 and d.min(0).max() < 1e-6, r.id


def test_elevation_azimuth_theta(dataset):
    for _, r in records(dataset):
        lab = r.extra["label"]
        p2 = read_p2(SAMPLE / "calib" / f"{lab['frame']}.txt")
        c = np.array(lab["location"]) - [0, lab["dimensions"][0] / 2, 0] + np.linalg.solve(p2[:, :3], p2[:, 3])
        # the camera is ~1.65 m above the road: it looks down at every car, elevation > 0
        assert r.elevation > 0 and math.isclose(r.elevation, math.asin(c[1] / np.linalg.norm(c)), abs_tol=1e-9)
        # NeMo's azimuth formula (wrapped), which is exact
        want = (lab["rotation_y"] + math.pi + math.atan2(c[2], c[0])) % (2 * math.pi)
        assert abs((r.azimuth - want + math.pi) % (2 * math.pi) - math.pi) < 1e-9
        assert abs(r.theta) < math.radians(1.0)  # the virtual camera's small roll


def test_record_pose_lands_on_the_crop_bbox(dataset):
    """The key test: the object box projected with the record's pose, distance 5 and crop camera
    covers the labelled 2D box mapped into the crop.

    Tolerance: the crop is cut from the real image, which around the crop centre is the virtual
    camera's image stretched by 1/cos^2(phi) radially and 1/cos(phi) tangentially (phi = off-axis
    angle, up to 22 deg here: area ratio ~1.26, IoU ~0.8 from this alone), and rendering at distance 5
    instead of the true |c|/4 changes the perspective (IoU ~0.88 for the near car of 000003). The
    observed IoUs are 0.82-0.91, so 0.75 leaves a margin; the exact reprojection of the 3D box into
    the crop agrees with the labelled box to > 0.9 (KITTI's own consistency)."""
    for _, r in records(dataset):
        lab = r.extra["label"]
        p2 = read_p2(SAMPLE / "calib" / f"{lab['frame']}.txt")
        cam = Camera(r.focal, (r.height, r.width), r.principal)
        uv, _ = project_points(torch.tensor(object_box(lab)), make_poses(*r.pose, dtype=torch.float64), cam)
        pred = extent(uv[0].numpy())
        exact = (p2_project(p2, devkit_corners(lab)) - r.extra["source_principal"]) * r.extra["crop_scale"] + [r.width / 2, r.height / 2]
        assert iou(extent(exact), r.bbox) > 0.9, r.id
        phi = math.radians(r.extra["off_axis_deg"])
        assert math.isclose(r.extra["stretch_radial"], 1 / math.cos(phi) ** 2)
        assert iou(pred, r.bbox) > 0.75, (r.id, iou(pred, r.bbox))
        # the mapped box: the label's box (+0.5 px convention) through the crop's affine map
        want = (np.array(lab["bbox"]).reshape(2, 2) + 0.5 - r.extra["source_principal"]) * r.extra["crop_scale"] + [r.width / 2, r.height / 2]
        assert np.allclose(r.bbox, want.reshape(-1))
        # the box centre is at the crop centre
        c2d = (p2_project(p2, (np.array(lab["location"]) - [0, lab["dimensions"][0] / 2, 0])[None]) - r.extra["source_principal"])
        assert np.abs(c2d).max() < 1e-9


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


@pytest.fixture
def sample_copy(tmp_path) -> Path:
    return Path(shutil.copytree(SAMPLE, tmp_path / "kitti"))


def test_bad_label_line(sample_copy, tmp_path, caplog):
    lp = sample_copy / "label_2/000003.txt"
    lp.write_text(lp.read_text().rstrip("\n") + "\nCar 0.00 0 1.0 1 2 3 4 1.5 1.6 4.0 1.0 1.7\n")
    n = len(lp.read_text().splitlines())
    with pytest.raises(DatasetError, match=f"000003.txt, line {n}: expected 15 fields"):
        read_labels(lp)
    out = tmp_path / "out"
    with pytest.raises(DatasetError, match=f"000003.txt, line {n}"):
        convert_kitti(sample_copy, out, scale=0.25, min_box_side=MIN_SIDE, progress=False)
    assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".out")]
    with caplog.at_level(logging.WARNING, logger="nvsm.data"):
        convert_kitti(sample_copy, out, scale=0.25, min_box_side=MIN_SIDE, on_error="skip", progress=False)
    assert any(f"000003.txt, line {n}" in m for m in caplog.messages)
    assert "000003_0" in [r.id for s, r in records(Dataset(out))]  # only the bad line was dropped
    lp.write_text("Car 0.00 0 x 614 181 727 284 1.57 1.73 4.15 1.00 1.75 13.22 1.62\n")
    with pytest.raises(DatasetError, match="000003.txt, line 1: not a number"):
        read_labels(lp)


@pytest.mark.parametrize("missing", ["image_2/000004.png", "calib/000004.txt"])
def test_missing_image_or_calib(sample_copy, tmp_path, caplog, missing):
    (sample_copy / missing).unlink()
    out = tmp_path / "out"
    with pytest.raises(DatasetError, match=Path(missing).name):
        convert_kitti(sample_copy, out, scale=0.25, min_box_side=MIN_SIDE, progress=False)
    assert not out.exists()
    with caplog.at_level(logging.WARNING, logger="nvsm.data"):
        convert_kitti(sample_copy, out, scale=0.25, min_box_side=MIN_SIDE, on_error="skip", progress=False)
    assert any(Path(missing).name in m for m in caplog.messages)
    assert sorted(r.id for s, r in records(Dataset(out))) == ["000001_1", "000002_1", "000003_0"]


def test_bad_calib(tmp_path):
    p = tmp_path / "c.txt"
    p.write_text("P0: 1 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(DatasetError, match="no P2"):
        read_p2(p)
    p.write_text("P2: 1 0 0 0 0 1 0 0 0 0 1\n")
    with pytest.raises(DatasetError, match="c.txt, line 1: P2 needs 12"):
        read_p2(p)


def test_split_frames():
    frames = [f"{i:06d}" for i in range(20)]
    a = split_frames(frames, 0.25, 3)
    assert a == split_frames(list(reversed(frames)), 0.25, 3) and len(a["test"]) == 5
    assert not set(a["train"]) & set(a["test"]) and sorted(a["train"] + a["test"]) == frames
    assert any(split_frames(frames, 0.25, s) != a for s in range(4, 8))
    assert split_frames(frames, 0.0, 0)["test"] == []
    with pytest.raises(ValueError, match="test_fraction"):
        split_frames(frames, 1.0, 0)
