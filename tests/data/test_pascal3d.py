"""PASCAL3D+ conversion on a tiny release built in the official layout (real .mat files)."""

from __future__ import annotations

import logging
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import scipy.io
import torch
from PIL import Image

from nvsm.data.format import Dataset, DatasetError, crop_size
from nvsm.data.pascal3d import convert_pascal3d, load_off, parse_record, read_annotation
from nvsm.geometry import Camera, make_poses, project_points

SCALE = 0.25
SIGMA = 3.0  # marker blob radius (source pixels)


def pascal_project(X, a, e, theta, d, fm, px, py):
    """PASCAL3D+'s project_3d.m (degrees in, MATLAB pixel coordinates out), written independently."""
    a, e, theta = map(math.radians, (a, e, theta))
    X = np.atleast_2d(np.asarray(X, dtype=np.float64))
    C = d * np.array([math.cos(e) * math.sin(a), -math.cos(e) * math.cos(a), math.sin(e)])
    Rz = np.array([[math.cos(-a), -math.sin(-a), 0], [math.sin(-a), math.cos(-a), 0], [0, 0, 1]])
    ex = -(math.pi / 2 - e)
    Rx = np.array([[1, 0, 0], [0, math.cos(ex), -math.sin(ex)], [0, math.sin(ex), math.cos(ex)]])
    R = Rx @ Rz
    xh = np.diag([fm, fm, -1.0]) @ (R @ (X - C).T)
    x = xh[:2] / xh[2]
    R2 = np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])
    x = R2 @ x
    x[1] = -x[1]
    return (x + np.array([[px], [py]])).T


def camera_axes_point(a, e, theta, xy):
    """A world point in the plane through the origin parallel to the image plane (camera x/y axes)."""
    from nvsm.geometry import camera_rotation

    R = camera_rotation(
        torch.tensor(math.radians(a), dtype=torch.float64),
        torch.tensor(math.radians(e), dtype=torch.float64),
        torch.tensor(math.radians(theta), dtype=torch.float64),
    ).numpy()
    return R.T @ np.array([xy[0], xy[1], 0.0])


# Objects of the tiny release. "markers": 3D points painted into the image at their PASCAL projection.
# Objects at distance 5 get a general 3D point (the rescaling is exact for every point there); others
# get a point in the plane through the origin parallel to the image (exact for any distance).
OBJ_A0 = dict(
    cls="car",
    a=-30.0,
    e=10.0,
    theta=5.0,
    d=5.0,
    focal=1.0,
    viewport=1500.0,
    px=200.3,
    py=150.6,
    cad=1,
    bbox=[120, 100, 290, 200],
    markers=[(0.0, 0.0, 0.0), (0.15, -0.3, 0.1)],
)
OBJ_B0 = dict(
    cls="car",
    a=200.0,
    e=20.0,
    theta=-8.0,
    d=8.0,
    focal=1.0,
    viewport=2000.0,
    px=120.2,
    py=110.7,
    cad=2,
    bbox=[60, 70, 190, 150],
    markers=[(0.0, 0.0, 0.0), tuple(camera_axes_point(200.0, 20.0, -8.0, (0.2, 0.1)))],
)
OBJ_B1 = dict(
    cls="car",
    a=90.0,
    e=5.0,
    theta=0.0,
    d=6.0,
    focal=1.0,
    viewport=1500.0,
    px=290.0,
    py=130.0,
    cad=1,
    bbox=[250, 100, 340, 170],
    truncated=1,
    markers=[(0.0, 0.0, 0.0)],
)
OBJ_D0 = dict(
    cls="car",
    a=120.0,
    e=-5.0,
    theta=3.0,
    d=4.0,
    focal=1.0,
    viewport=1200.0,
    px=150.0,
    py=100.0,
    cad=2,
    bbox=[90, 60, 210, 140],
    markers=[(0.0, 0.0, 0.0), tuple(camera_axes_point(120.0, -5.0, 3.0, (-0.15, 0.05)))],
)
PERSON = dict(cls="person", viewpoint=None)
OBJ_C0 = dict(
    cls="car",
    a=10.0,
    e=0.0,
    theta=0.0,
    d=0.0,
    focal=1.0,
    viewport=1500.0,
    px=100.0,
    py=100.0,
    cad=1,
    bbox=[50, 50, 150, 150],
    markers=[],
)
OBJ_D1 = dict(
    cls="car",
    a=0.0,
    e=0.0,
    theta=0.0,
    d=6.0,
    focal=1.0,
    viewport=1500.0,
    px=60.0,
    py=40.0,
    cad=1,
    bbox=[30, 20, 90, 60],
    difficult=1,
    markers=[],
)

IMAGES = {
    # name: (split, (W, H), objects)
    "n0001_a": ("train", (400, 300), [OBJ_A0, PERSON]),
    "n0001_b": ("train", (360, 240), [OBJ_B0, OBJ_B1]),
    "n0001_c": ("train", (320, 240), [OBJ_C0]),
    "n0002_d": ("val", (300, 200), [OBJ_D0, OBJ_D1]),
}

CAD_BOXES = {"01": ((-0.2, 0.2), (-0.45, 0.5), (-0.15, 0.16)), "02": ((-0.25, 0.22), (-0.5, 0.4), (-0.1, 0.2))}


def box_off(ranges) -> str:
    (x0, x1), (y0, y1), (z0, z1) = ranges
    v = [(x, y, z) for x in (x0, x1) for y in (y0, y1) for z in (z0, z1)]
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    lines = (
        ["OFF", "# a box", f"{len(v)} {len(quads)} 0"]
        + [" ".join(f"{c:g}" for c in p) for p in v]
        + ["4 " + " ".join(map(str, q)) for q in quads]
    )
    return "\n".join(lines) + "\n"


def _object_struct(o: dict) -> dict:
    if o.get("viewpoint", "") is None:
        vp = np.zeros((0, 0))
    else:
        vp = {
            "azimuth_coarse": o["a"],
            "azimuth": o["a"],
            "elevation_coarse": o["e"],
            "elevation": o["e"],
            "distance": o["d"],
            "focal": o["focal"],
            "px": o["px"],
            "py": o["py"],
            "theta": o["theta"],
            "error": 1.2,
            "interval_azimuth": 7.5,
            "interval_elevation": 7.5,
            "num_anchor": 6.0,
            "viewport": o["viewport"],
        }
        for f in o.get("vp_drop", ()):
            del vp[f]
    return {
        "class": o["cls"],
        "view": "Frontal",
        "bbox": np.array([o.get("bbox", [1, 1, 10, 10])], dtype=np.float64),
        "truncated": float(o.get("truncated", 0)),
        "occluded": float(o.get("occluded", 0)),
        "difficult": float(o.get("difficult", 0)),
        "viewpoint": vp,
        "cad_index": float(o.get("cad", 1)),
        "anchors": np.zeros((0, 0)),
    }


def write_mat(path: Path, name: str, size, objects, drop_viewpoint: bool = False) -> None:
    fields = ["class", "view", "bbox", "truncated", "occluded", "difficult", "viewpoint", "cad_index", "anchors"]
    if drop_viewpoint:
        fields.remove("viewpoint")
    arr = np.zeros((1, len(objects)), dtype=[(f, object) for f in fields])  # a MATLAB 1xK struct array
    for k, o in enumerate(objects):
        s = _object_struct(o)
        arr[0, k] = tuple(s[f] for f in fields)
    record = {
        "filename": f"{name}.JPEG",
        "folder": "car_imagenet",
        "database": "ImageNet",
        "imgsize": np.array([[size[0], size[1], 3]], dtype=np.float64),
        "objects": arr,
    }
    scipy.io.savemat(str(path), {"record": record})


def paint_image(size, objects) -> Image.Image:
    w, h = size
    img = np.zeros((h, w), dtype=np.float64)
    cols, rows = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    for o in objects:
        for X in o.get("markers", []):
            xm, ym = pascal_project(
                X, o["a"], o["e"], o["theta"], o["d"], o["focal"] * o["viewport"], o["px"], o["py"]
            )[0]
            u, v = xm - 0.5, ym - 0.5  # MATLAB pixel centres are integers; nvsm's are at +0.5
            img += np.exp(-((cols - u) ** 2 + (rows - v) ** 2) / (2 * SIGMA**2))
    g = (np.clip(img, 0, 1) * 255).round().astype(np.uint8)
    return Image.fromarray(np.stack([g, g, g], -1))


def build_release(root: Path) -> Path:
    for d in ("Images/car_imagenet", "Annotations/car_imagenet", "Image_sets", "CAD/car"):
        (root / d).mkdir(parents=True, exist_ok=True)
    lists = {"train": [], "val": []}
    for name, (split, size, objs) in IMAGES.items():
        write_mat(root / "Annotations/car_imagenet" / f"{name}.mat", name, size, objs)
        paint_image(size, objs).save(root / "Images/car_imagenet" / f"{name}.JPEG", quality=97)
        lists[split].append(name)
    for split, names in lists.items():
        (root / "Image_sets" / f"car_imagenet_{split}.txt").write_text("\n".join(names) + "\n")
    for nn, ranges in CAD_BOXES.items():
        (root / "CAD/car" / f"{nn}.off").write_text(box_off(ranges))
    (root / "CAD/car/notes.txt").write_text("not a model\n")
    return root


@pytest.fixture(scope="module")
def release(tmp_path_factory) -> Path:
    return build_release(tmp_path_factory.mktemp("p3d") / "PASCAL3D+_release1.1")


@pytest.fixture(scope="module")
def converted(release, tmp_path_factory) -> Path:
    return convert_pascal3d(release, tmp_path_factory.mktemp("out") / "p3d", scale=SCALE, progress=False)


@pytest.fixture
def release_copy(release, tmp_path) -> Path:
    return Path(shutil.copytree(release, tmp_path / "release"))


def blob_centroid(img: np.ndarray, uv, half: int = 7) -> np.ndarray:
    u, v = uv
    c0, r0 = int(round(u)) - half, int(round(v)) - half
    assert c0 >= 0 and r0 >= 0 and c0 + 2 * half < img.shape[1] and r0 + 2 * half < img.shape[0], (
        f"marker {uv} too close to the border"
    )
    win = img[r0 : r0 + 2 * half + 1, c0 : c0 + 2 * half + 1].astype(np.float64)
    win = np.clip(win - 8.0, 0, None)  # suppress JPEG noise
    rr, cc = np.mgrid[r0 : r0 + 2 * half + 1, c0 : c0 + 2 * half + 1]
    return np.array([(win * (cc + 0.5)).sum() / win.sum(), (win * (rr + 0.5)).sum() / win.sum()])


# --------------------------------------------------------------------------------------------


def test_load_off_and_errors(tmp_path):
    p = tmp_path / "01.off"
    p.write_text(box_off(CAD_BOXES["01"]))
    v, f = load_off(p)
    assert v.shape == (8, 3) and f.shape == (12, 3) and f.dtype == np.int64  # quads -> 2 triangles each
    assert np.allclose(v.min(0), [-0.2, -0.45, -0.15]) and np.allclose(v.max(0), [0.2, 0.5, 0.16])
    (tmp_path / "inline.off").write_text("OFF 3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
    assert load_off(tmp_path / "inline.off")[1].tolist() == [[0, 1, 2]]
    bad = {
        "missing.off": None,
        "notoff.off": "PLY\n3 1 0\n",
        "short.off": "OFF\n8 12 0\n0 0 0\n",
        "index.off": "OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n",
        "nan.off": "OFF\n3 1 0\n0 0 x\n1 0 0\n0 1 0\n3 0 1 2\n",
    }
    for name, text in bad.items():
        if text is not None:
            (tmp_path / name).write_text(text)
        with pytest.raises(DatasetError, match=name):
            load_off(tmp_path / name)


def test_reader_handles_loadmat_variants(release):
    path = release / "Annotations/car_imagenet/n0001_a.mat"
    rec = read_annotation(path)
    assert (rec.width, rec.height) == (400, 300) and [o.cls for o in rec.objects] == ["car", "person"]
    assert rec.objects[1].viewpoint is None and rec.objects[0].viewpoint["azimuth"] == -30.0
    assert rec.objects[0].bbox == (120.0, 100.0, 290.0, 200.0) and rec.objects[0].cad_index == 1
    for kw in ({}, {"squeeze_me": True}, {"struct_as_record": False}, {"squeeze_me": True, "struct_as_record": False}):
        other = parse_record(scipy.io.loadmat(str(path), **kw)["record"], path)
        assert other.objects == rec.objects, kw
    # a single-object record (MATLAB 1x1 struct array, squeezed to a bare struct)
    single = release.parent / "single.mat"
    write_mat(single, "single", (100, 80), [OBJ_A0])
    for kw in ({}, {"squeeze_me": True, "struct_as_record": False}):
        r = parse_record(scipy.io.loadmat(str(single), **kw)["record"], single)
        assert len(r.objects) == 1 and r.objects[0].viewpoint["px"] == OBJ_A0["px"]


def test_records_crops_and_markers(converted):
    ds = Dataset(converted)
    assert ds.categories == ["car"] and ds.splits("car") == ["test", "train"]
    train, test = ds.split("car", "train"), ds.split("car", "test")
    # kept: a_0 and b_0 (b_1 truncated, c_0 distance 0, person ignored); d_0 (d_1 difficult)
    assert [r.id for r in train] == ["n0001_a_0", "n0001_b_0"] and [r.id for r in test] == ["n0002_d_0"]
    h, w = crop_size("car", SCALE)
    objs = {"n0001_a_0": OBJ_A0, "n0001_b_0": OBJ_B0, "n0002_d_0": OBJ_D0}
    for split in (train, test):
        for rec in split:
            o = objs[rec.id]
            assert rec.source == "pascal3d" and rec.occlusion_level == 0 and rec.instance == f"cad{o['cad']:02d}"
            assert math.isclose(rec.azimuth, math.radians(o["a"]) % (2 * math.pi), abs_tol=1e-9)
            assert 0 <= rec.azimuth < 2 * math.pi
            assert math.isclose(rec.elevation, math.radians(o["e"]), abs_tol=1e-9)
            assert math.isclose(rec.theta, math.radians(o["theta"]), abs_tol=1e-9)
            assert rec.distance == 5.0 and math.isclose(rec.focal, 3000 * SCALE)
            assert (rec.height, rec.width) == (h, w) and rec.principal == [w / 2, h / 2]
            assert (
                rec.extra["cad_index"] == o["cad"]
                and rec.extra["truncated"] is False
                and rec.extra["image_name"] == rec.id[:-2]
            )
            # bbox: MATLAB [x1 y1 x2 y2] (1-based, inclusive) -> continuous box, mapped into the crop
            r = 600.0 * o["d"] / (o["focal"] * o["viewport"]) * SCALE
            x1, y1, x2, y2 = o["bbox"]
            pu, pv = o["px"] - 0.5, o["py"] - 0.5
            want = [(x1 - 1 - pu) * r + w / 2, (y1 - 1 - pv) * r + h / 2, (x2 - pu) * r + w / 2, (y2 - pv) * r + h / 2]
            assert np.allclose(rec.bbox, want, atol=1e-6)
            # markers: the crop shows each painted 3D point where the record's pose and crop camera put it
            img = np.asarray(split.load_image(rec).convert("L"))
            assert img.shape == (h, w)
            cam = Camera(rec.focal, (rec.height, rec.width), rec.principal)
            pose = make_poses(*rec.pose, dtype=torch.float64)
            uv, _ = project_points(torch.tensor(o["markers"], dtype=torch.float64), pose, cam)
            for X, p in zip(o["markers"], uv[0].numpy()):
                if X == (0.0, 0.0, 0.0):
                    assert np.allclose(p, [w / 2, h / 2], atol=1e-9)  # the object origin is the crop centre
                got = blob_centroid(img, p)
                assert np.abs(got - p).max() < 0.5, (rec.id, X, got, p)


def test_generator_metadata_cuboid_and_counts(converted):
    meta = Dataset(converted).meta
    gen = meta["generator"]
    want = [[min(r[a][0] for r in CAD_BOXES.values()), max(r[a][1] for r in CAD_BOXES.values())] for a in range(3)]
    assert np.allclose(gen["cuboid_ranges"]["car"], want)
    assert gen["counts"]["kept"] == 3 and gen["counts"]["no_distance"] == 1 and gen["counts"]["filtered"] == 2
    assert gen["scale"] == SCALE and meta["source"] == "pascal3d"


def test_keep_flags(release, tmp_path):
    out = convert_pascal3d(
        release, tmp_path / "all", scale=SCALE, keep_truncated=True, keep_difficult=True, progress=False
    )
    ids = [r.id for r in Dataset(out).split("car", "train")]
    assert ids == ["n0001_a_0", "n0001_b_0", "n0001_b_1"]
    rec = Dataset(out).split("car", "train").by_id()["n0001_b_1"]
    assert rec.extra["truncated"] is True


def _missing_image(root: Path) -> Path:
    p = root / "Images/car_imagenet/n0001_b.JPEG"
    p.unlink()
    return p


def _truncated_image(root: Path) -> Path:
    p = root / "Images/car_imagenet/n0001_b.JPEG"
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2])
    return p


def _no_viewpoint(root: Path) -> Path:
    p = root / "Annotations/car_imagenet/n0001_b.mat"
    write_mat(p, "n0001_b", IMAGES["n0001_b"][1], IMAGES["n0001_b"][2], drop_viewpoint=True)
    return p


def _incomplete_viewpoint(root: Path) -> Path:
    p = root / "Annotations/car_imagenet/n0001_b.mat"
    objs = [{**IMAGES["n0001_b"][2][0], "vp_drop": ["focal"]}, IMAGES["n0001_b"][2][1]]
    write_mat(p, "n0001_b", IMAGES["n0001_b"][1], objs)
    return p


@pytest.mark.parametrize("breaker", [_missing_image, _truncated_image, _no_viewpoint, _incomplete_viewpoint])
def test_bad_input_stop_and_skip(release_copy, tmp_path, caplog, breaker):
    bad = breaker(release_copy)
    out = tmp_path / "out"
    with pytest.raises(DatasetError, match=bad.name):
        convert_pascal3d(release_copy, out, scale=SCALE, progress=False)
    assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".out")]  # no half-made dataset
    with caplog.at_level(logging.WARNING, logger="nvsm.data.pascal3d"):
        convert_pascal3d(release_copy, out, scale=SCALE, on_error="skip", progress=False)
    assert any(bad.name in m for m in caplog.messages)
    ids = [r.id for r in Dataset(out).split("car", "train")]
    assert ids == ["n0001_a_0"]  # n0001_b skipped, the rest converted


def test_unknown_category(release, tmp_path, caplog):
    with pytest.raises(DatasetError, match="spaceship"):
        convert_pascal3d(release, tmp_path / "x", categories=["car", "spaceship"], scale=SCALE, progress=False)
    assert not (tmp_path / "x").exists()
    with caplog.at_level(logging.WARNING, logger="nvsm.data.pascal3d"):
        out = convert_pascal3d(
            release, tmp_path / "x", categories=["car", "spaceship"], scale=SCALE, on_error="skip", progress=False
        )
    assert any("spaceship" in m for m in caplog.messages)
    assert Dataset(out).categories == ["car"]
    with pytest.raises(DatasetError, match="nothing to convert"):
        convert_pascal3d(
            release, tmp_path / "y", categories=["spaceship"], scale=SCALE, on_error="skip", progress=False
        )


def test_failed_overwrite_keeps_the_old_dataset(release_copy, tmp_path, converted):
    out = Path(shutil.copytree(converted, tmp_path / "old"))
    before = (out / "dataset.json").read_text()
    with pytest.raises(FileExistsError):
        convert_pascal3d(release_copy, out, scale=SCALE, progress=False)
    _missing_image(release_copy)
    with pytest.raises(DatasetError):
        convert_pascal3d(release_copy, out, scale=SCALE, overwrite=True, progress=False)
    assert (out / "dataset.json").read_text() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old", "release"]


def test_bad_arguments(release, tmp_path):
    with pytest.raises(ValueError, match="on_error"):
        convert_pascal3d(release, tmp_path / "o", on_error="ignore")
    with pytest.raises(ValueError, match="subset"):
        convert_pascal3d(release, tmp_path / "o", subset="pascal")
    with pytest.raises(DatasetError, match="Annotations"):
        convert_pascal3d(tmp_path, tmp_path / "o")
