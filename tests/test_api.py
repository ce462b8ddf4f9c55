"""nvsm.load_run / predict / evaluate and ``nvsm predict`` on photos.

Fast: the run is a randomly initialised model written with the checkpoint writer training uses (no
training), the "photos" are renders of its cuboid. What is checked does not depend on the weights:
the crop path, the camera-frame geometry, the per-image error handling and the output files.
"""

from __future__ import annotations

import csv
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

import nvsm
from common import CROP, make_run, png_header_only, render_photo, write_tiny_dataset
from nvsm.api import MIN_BOX_SIDE, LoadedRun, load_run
from nvsm.cli import main
from nvsm.data.kitti import KITTI_TO_PASCAL_CAMERA, KITTI_TO_PASCAL_OBJECT, KittiLabel, car_view, kitti_box_corners
from nvsm.data.photos import default_focal
from nvsm.geometry import (
    CV_FROM_PASCAL_CAMERA,
    camera_rotation_to_viewpoint,
    pose_to_rotation,
    project_camera_points,
    ray_rotation,
    viewpoint_to_camera_rotation,
)

SRC = Path(__file__).resolve().parents[1] / "src"


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    return make_run(tmp_path_factory.mktemp("api") / "run")


@pytest.fixture(scope="module")
def run(run_dir) -> LoadedRun:
    r = load_run(run_dir)
    r.pose_config.steps = 10
    return r


# ------------------------------------------------------------------------------------------ crops


def test_a_crop_pasted_into_a_photo_gives_the_same_pose(run):
    """Known answer: a render pasted into a larger black photo at a box is cropped as the render itself
    (same scale, the box centre on the crop centre), so both give the same pose."""
    photo = render_photo(run, (90, 230), 1000.0)
    canvas = np.zeros((400, 700, 3), np.uint8)
    ox, oy = 211, 137
    canvas[oy : oy + 90, ox : ox + 230] = photo
    box = (ox, oy, ox + 230, oy + 90)
    a, b = run.prepare(photo, focal=900.0), run.prepare(canvas, box=box, focal=900.0)
    assert a.info.scale == b.info.scale
    assert np.allclose(b.info.to_crop(np.array([ox + 115.0, oy + 45.0])), [CROP[1] / 2, CROP[0] / 2])
    assert np.asarray(a.crop).max() > 100  # the render is in the crop
    assert np.array_equal(np.asarray(a.crop), np.asarray(b.crop))  # to the bit
    pa, pb = run.predict(photo, focal=900.0), run.predict(canvas, box=box, focal=900.0)
    for k in ("azimuth", "elevation", "theta", "crop_distance", "distance", "confidence", "failed"):
        assert getattr(pa, k) == getattr(pb, k), k
    # the render's box is centred on its optical axis: its camera-frame rotation is the pose's own
    angles = torch.tensor([pa.azimuth, pa.elevation, pa.theta], dtype=torch.float64)
    assert np.allclose(pa.rotation, pose_to_rotation(angles).numpy())
    assert np.allclose(pa.ray, [0, 0, -1])
    # the canvas box is off-axis: the same viewpoint, turned by the ray
    assert np.allclose(
        pb.rotation,
        viewpoint_to_camera_rotation(torch.tensor([pb.azimuth, pb.elevation, pb.theta]), torch.tensor(pb.ray)).numpy(),
    )


def test_box_is_centred_and_scaled_like_the_photos_converter(run):
    from nvsm.data.photos import photo_crop

    img = Image.fromarray(np.random.default_rng(0).integers(0, 255, (300, 500, 3), dtype=np.uint8))
    box = (100.0, 50.0, 300.0, 130.0)
    pc = run.prepare(img, box=box, focal=600.0)
    ref = photo_crop(img, box, "car", 0.25, focal=600.0)
    assert np.array_equal(np.asarray(pc.crop), np.asarray(ref.crop)) and pc.info.scale == ref.info.scale
    x0, y0, x1, y1 = pc.info.bbox
    assert (x0 + x1) / 2 == pytest.approx(CROP[1] / 2) and (y0 + y1) / 2 == pytest.approx(CROP[0] / 2)
    # the focal changes the assumed distance, not the crop
    pc2 = run.prepare(img, box=box, focal=1800.0)
    assert pc2.info.scale == pytest.approx(pc.info.scale) and pc2.distance == pytest.approx(3 * pc.distance)
    assert np.array_equal(np.asarray(pc2.crop), np.asarray(pc.crop))
    # a box reaching out of the photo is clipped
    assert run.prepare(img, box=(-50, -20, 120, 100)).box == (0.0, 0.0, 120.0, 100.0)


def test_default_focal_is_a_55_degree_field_of_view_across_the_longer_side():
    assert default_focal(4000, 3000) == pytest.approx(2000 / math.tan(math.radians(27.5)))
    assert default_focal(3000, 4000) == default_focal(4000, 3000)


# ------------------------------------------------------------------------------------ camera frame


KITTI_P2 = np.array([[721.5377, 0.0, 609.5, 44.85728], [0.0, 721.5377, 172.5, 0.2163791], [0.0, 0.0, 1.0, 0.002745884]])
"""KITTI's P2 with the principal point moved to an image centre (1220 x 346 pixels, +0.5 for nvsm's pixels)."""


def kitti_label(x: float, z: float, ry: float, y: float = 1.65) -> KittiLabel:
    return KittiLabel(
        frame="f",
        line=0,
        type="Car",
        truncated=0.0,
        occluded=0,
        alpha=0.0,
        bbox=(0, 0, 1, 1),
        dimensions=(1.52, 1.63, 3.9),
        location=(x, y, z),
        rotation_y=ry,
    )


@pytest.mark.parametrize("x, z, ry", [(-4.2, 14.0, 1.2), (5.1, 9.0, -2.9), (0.4, 30.0, 0.1), (-8.0, 11.0, -1.6)])
def test_camera_frame_rotation_round_trips_with_the_kitti_converter(run, x, z, ry):
    """On KITTI-like labels: the converter's viewpoint (relative to the ray to the car) turned into the
    camera frame is the labelled rotation ``F Ry(ry) M``; predict's result for that viewpoint, with the
    box centred on the car, puts the car's 3D box where P2 projects the label's corners."""
    lab = kitti_label(x, z, ry)
    view = car_view(lab, KITTI_P2, metres_per_unit=4.0)
    c, s = math.cos(ry), math.sin(ry)
    rot_cam = KITTI_TO_PASCAL_CAMERA @ np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]) @ KITTI_TO_PASCAL_OBJECT
    t = np.linalg.solve(KITTI_P2[:, :3], KITTI_P2[:, 3])
    centre = np.array(lab.location) - [0, lab.dimensions[0] / 2, 0] + t  # camera 2, KITTI axes
    ray = KITTI_TO_PASCAL_CAMERA @ centre
    angles = torch.tensor([view.azimuth, view.elevation, view.theta], dtype=torch.float64)
    assert np.allclose(viewpoint_to_camera_rotation(angles, ray).numpy(), rot_cam, atol=1e-12)
    back, rv = camera_rotation_to_viewpoint(rot_cam, ray)
    assert np.allclose(back.numpy(), angles.numpy(), atol=1e-12) and np.allclose(rv.numpy(), view.rotation, atol=1e-12)
    assert np.allclose(ray_rotation(ray).numpy() @ ray / np.linalg.norm(ray), [0, 0, -1])

    # predict's path: a photo with P2's focal and its principal point at the centre, a box centred
    # on the projected car centre; the crop "sees" the car at distance 5 * true / assumed
    f = float(KITTI_P2[0, 0])
    photo = Image.new("RGB", (1220, 346))
    u, v = view.principal
    pc = run.prepare(photo, box=(u - 60, v - 25, u + 60, v + 25), focal=f)
    pose = torch.tensor([*angles.tolist(), 5.0 * view.distance / pc.distance], dtype=torch.float64)
    pred = pc.prediction(pose, 0.5, False)
    assert np.allclose(pred.rotation, rot_cam, atol=1e-9)
    assert np.allclose(pred.translation, ray / 4.0, atol=1e-9)  # metres_per_unit 4
    assert np.allclose(pred.rotation_opencv, CV_FROM_PASCAL_CAMERA @ rot_cam)
    # the 3D box drawn by --viz (object frame: z up, front -y) lands on the label's corners
    h, w, length = lab.dimensions
    signs = [(sx, sy, sz) for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]
    obj = np.array([[sx * w / 2, sy * length / 2, sz * h / 2] for sx, sy, sz in signs]) / 4
    uv, depth = project_camera_points(obj @ pred.rotation.T + pred.translation, pred.camera)
    ph = (KITTI_P2 @ np.c_[kitti_box_corners(lab), np.ones(8)].T).T
    want = ph[:, :2] / ph[:, 2:] + 0.5
    dist = np.linalg.norm(uv.numpy()[:, None] - want[None], axis=-1)
    assert (depth > 0).all() and dist.min(1).max() < 1e-6 and dist.min(0).max() < 1e-6


# ------------------------------------------------------------------------------------ the API


def test_load_run_and_predict_inputs(run_dir, run, tmp_path):
    photo = render_photo(run, (90, 230), 1000.0)
    p = run.predict(Image.fromarray(photo))  # PIL, whole image
    assert p.box == (0.0, 0.0, 230.0, 90.0) and p.image_size == (90, 230) and p.focal == default_focal(230, 90)
    assert 0 <= p.azimuth < 2 * math.pi and not p.failed and math.isfinite(p.confidence)
    assert np.allclose(p.rotation @ p.rotation.T, np.eye(3), atol=1e-9)
    path = tmp_path / "photo.png"
    Image.fromarray(photo).save(path)
    q = run.predict(str(path))  # a path
    assert q.azimuth == pytest.approx(p.azimuth, abs=1e-6)
    batch = run.predict([photo, photo], box=[None, (10, 5, 200, 80)], focal=[500.0, None])
    assert len(batch) == 2 and batch[0].focal == 500.0 and batch[1].box == (10.0, 5.0, 200.0, 80.0)
    assert batch[0].azimuth == pytest.approx(p.azimuth, abs=1e-3)
    assert run.predict([]) == []
    assert load_run(run_dir / "model.pt").method == "nemo" and run.category == "car"
    d = p.to_dict()
    assert d["azimuth_deg"] == pytest.approx(math.degrees(p.azimuth)) and len(d["rotation"]) == 3
    json.dumps(d)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"box": (10, 10, 5, 50)}, "x1 > x0"),
        ({"box": (10, 10, 50)}, "4 finite numbers"),
        ({"box": (10, 10, float("nan"), 50)}, "4 finite numbers"),
        ({"box": (400, 10, 500, 50)}, "outside"),
        ({"box": (10, 10, 10 + MIN_BOX_SIDE / 2, 50)}, "too small"),
        ({"focal": -3.0}, "focal"),
        ({"device": "cuda:0"}, "CUDA"),
    ],
)
def test_predict_refuses_bad_input(run, kwargs, match):
    if kwargs.get("device") and torch.cuda.is_available():
        pytest.skip("CUDA is available here")
    photo = np.zeros((90, 230, 3), np.uint8)
    with pytest.raises(ValueError, match=match):
        run.predict(photo, **kwargs)


def test_photo_files_are_turned_as_their_exif_says(run, tmp_path):
    """A phone photo stored sideways with EXIF Orientation 6 (turn 90 degrees clockwise) is predicted
    as a viewer shows it: the box refers to the upright photo."""
    upright = np.zeros((120, 200, 3), np.uint8)
    upright[20:60, 30:170] = (250, 30, 30)
    exif = Image.Exif()
    exif[0x0112] = 6
    Image.fromarray(np.rot90(upright, 1).copy()).save(tmp_path / "phone.jpg", exif=exif, quality=95)  # stored 200 x 120
    box = (30, 20, 170, 60)
    got = run.prepare(tmp_path / "phone.jpg", box=box)
    want = run.prepare(upright, box=box)
    assert got.image_size == (120, 200)
    assert np.abs(np.asarray(got.crop, dtype=int) - np.asarray(want.crop, dtype=int)).mean() < 3  # JPEG noise


def test_predict_refuses_bad_images(run):
    with pytest.raises(ValueError, match="too small"):
        run.predict(np.zeros((1, 1, 3), np.uint8))
    with pytest.raises(ValueError, match="uint8"):
        run.predict(np.zeros((50, 50, 3), np.float32))
    with pytest.raises(TypeError, match="PIL"):
        run.predict(42)
    with pytest.raises(ValueError, match="image 1: .*too small"):
        run.predict([np.zeros((50, 50, 3), np.uint8), np.zeros((2, 2, 3), np.uint8)])
    with pytest.raises(ValueError, match="list of 2 boxes"):
        run.predict([np.zeros((50, 50, 3), np.uint8)] * 2, box=(0, 0, 20, 20))


def test_load_run_refusals(tmp_path):
    with pytest.raises(ValueError, match="no such run"):
        load_run(tmp_path / "nothing")
    (tmp_path / "unfinished").mkdir()
    (tmp_path / "unfinished" / "checkpoint.pt").write_bytes(b"x")
    with pytest.raises(ValueError, match="is the run finished"):
        load_run(tmp_path / "unfinished")
    (tmp_path / "spec").mkdir()
    (tmp_path / "spec" / "classifier.pt").write_bytes(b"x")
    with pytest.raises(ValueError, match="classification-baseline"):
        load_run(tmp_path / "spec")
    (tmp_path / "junk.pt").write_text("not a checkpoint")
    with pytest.raises(ValueError, match="junk.pt"):
        load_run(tmp_path / "junk.pt")
    make_run(tmp_path / "other", method="mystery")
    with pytest.raises(ValueError, match="'mystery' run"):
        load_run(tmp_path / "other")


def test_anchors_runs_load_and_predict(tmp_path):
    """`nvsm train --method anchors` writes a PoseModel's model.pt: load_run (so nvsm eval and
    nvsm predict) takes it as it takes NeMo's and NVSM's."""
    run = load_run(make_run(tmp_path / "anchors", method="anchors"))
    run.pose_config.steps = 1
    assert run.method == "anchors"
    pose = run.predict(np.zeros((40, 60, 3), np.uint8))
    assert math.isfinite(pose.azimuth) and pose.rotation.shape == (3, 3)


@pytest.mark.slow  # 13 s on 2 shared cores (a fresh interpreter imports torch)
def test_python_c_predict(run_dir, tmp_path):
    """The issue's one-liner, in a fresh interpreter."""
    photo = tmp_path / "car.png"
    Image.new("RGB", (400, 300), (90, 120, 200)).save(photo)
    code = (
        f"import nvsm; from PIL import Image; r = nvsm.load_run({str(run_dir)!r}); "
        f"print(r.predict(Image.open({str(photo)!r}), box=(50, 60, 350, 220)))"
    )
    env = {
        **os.environ,
        "OMP_NUM_THREADS": "1",
        "PYTHONPATH": os.pathsep.join([str(SRC), os.environ.get("PYTHONPATH", "")]),
    }
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "PosePrediction(azimuth=" in out.stdout and "box=(50.0, 60.0, 350.0, 220.0)" in out.stdout


# ------------------------------------------------------------------------------------ evaluate


@pytest.fixture(scope="module")
def tiny_data(run, tmp_path_factory) -> Path:
    return write_tiny_dataset(run, tmp_path_factory.mktemp("api-data") / "ds")


def test_evaluate_returns_what_nvsm_eval_writes(run_dir, tiny_data, tmp_path):
    res = nvsm.evaluate(run_dir, tiny_data, "test", steps=3, progress=False)
    assert res["n_images"] == 3 and res["method"] == "nemo" and res["category"] == "car" and res["split"] == "test"
    assert [p["id"] for p in res["predictions"]] == ["r0", "r1", "r2"]
    assert (
        main(
            [
                "eval",
                "--run",
                str(run_dir),
                "--data",
                str(tiny_data),
                "--steps",
                "3",
                "--no-progress",
                "--out",
                str(tmp_path),
            ]
        )
        == 0
    )
    written = json.loads((tmp_path / "eval_ds_test_default_steps3.json").read_text())
    res = json.loads(json.dumps(res))
    for k in ("overall", "by_occlusion", "failed", "n_images", "method", "category", "split", "pose_config"):
        assert written[k] == res[k], k
    assert [p["pose"] for p in written["predictions"]] == [p["pose"] for p in res["predictions"]]
    assert nvsm.evaluate(load_run(run_dir), tiny_data, limit=2, steps=3, progress=False)["n_images"] == 2
    with pytest.raises(ValueError, match="limit"):
        nvsm.evaluate(run_dir, tiny_data, limit=0)
    with pytest.raises(ValueError, match="schedule"):
        nvsm.evaluate(run_dir, tiny_data, schedule="fast")
    with pytest.raises(ValueError, match="steps: must be at least 0"):
        nvsm.evaluate(run_dir, tiny_data, steps=-1)
    with pytest.raises(ValueError, match="starts: must be at least 1"):
        nvsm.evaluate(run_dir, tiny_data, starts=0)
    with pytest.raises(ValueError, match="'nemo' schedule has its own 300 steps"):  # not silently ignored
        nvsm.evaluate(run_dir, tiny_data, schedule="nemo", steps=3)


def test_a_shorter_or_partial_evaluation_keeps_the_full_one(run_dir, tiny_data, tmp_path):
    """`nvsm eval --steps/--starts/--limit` write files of their own: a quick check never replaces
    the full evaluation's files."""
    full = tmp_path / "eval_ds_test_default.json"
    full.write_text("{}")  # stands for a full evaluation
    base = ["eval", "--run", str(run_dir), "--data", str(tiny_data), "--no-progress", "--out", str(tmp_path)]
    assert main([*base, "--steps", "1", "--limit", "2"]) == 0
    assert main([*base, "--steps", "0", "--starts", "2"]) == 0
    assert full.read_text() == "{}"
    assert json.loads((tmp_path / "eval_ds_test_default_steps1_limit2.json").read_text())["n_images"] == 2
    res = json.loads((tmp_path / "eval_ds_test_default_steps0_starts2.json").read_text())
    assert res["n_images"] == 3 and res["pose_config"]["steps"] == 0 and res["pose_config"]["starts"] == 2
    assert main([*base, "--steps", "0", "--flip-test"]) == 0  # test-time mirroring: a file of its own
    res = json.loads((tmp_path / "eval_ds_test_default_steps0_flip.json").read_text())
    assert res["n_images"] == 3 and res["pose_config"]["flip_test"]


# ------------------------------------------------------------------------------------ nvsm predict


def test_predict_command_survives_bad_images(run, run_dir, tmp_path, capsys):
    """Issue 16 item 5: a decompression bomb, a 1x1 image, a broken and a truncated file each get an
    error entry; the good image is still predicted; the exit code says something failed."""
    folder = tmp_path / "photos"
    folder.mkdir()
    Image.fromarray(render_photo(run, (90, 230), 1000.0)).save(folder / "a_good.png")
    png_header_only(folder / "b_bomb.png", 15000, 15000)
    Image.new("RGB", (1, 1)).save(folder / "c_tiny.png")
    (folder / "d_broken.jpg").write_text("not an image")
    data = (folder / "a_good.png").read_bytes()
    (folder / "e_truncated.png").write_bytes(data[: len(data) // 2])
    (folder / "notes.txt").write_text("not taken: not an image suffix")
    out = tmp_path / "out.jsonl"
    rc = main(["predict", "--run", str(run_dir), str(folder), "--out", str(out), "--no-progress"])
    assert rc == 1
    printed = json.loads(capsys.readouterr().out)
    assert [Path(r["image"]).name for r in printed] == [
        "a_good.png",
        "b_bomb.png",
        "c_tiny.png",
        "d_broken.jpg",
        "e_truncated.png",
    ]
    good, bomb, tiny, broken, trunc = printed
    assert "error" not in good and 0 <= good["azimuth_deg"] < 360
    assert "b_bomb.png" in bomb["error"] and "decompression bomb" in bomb["error"]
    assert "c_tiny.png" in tiny["error"] and "too small" in tiny["error"]
    assert "d_broken.jpg" in broken["error"] and "e_truncated.png" in trunc["error"]
    assert [json.loads(x) for x in out.read_text().splitlines()] == printed
    # one good image alone: exit 0
    assert main(["predict", "--run", str(run_dir), str(folder / "a_good.png"), "--no-progress"]) == 0


def test_predict_command_boxes_file_csv_and_overlays(run, run_dir, tmp_path, capsys):
    photo = np.zeros((300, 500, 3), np.uint8)
    photo[100:190, 150:380] = render_photo(run, (90, 230), 1000.0)
    (tmp_path / "img").mkdir()
    Image.fromarray(photo).save(tmp_path / "img" / "street.png")
    Image.fromarray(photo[:, ::-1].copy()).save(tmp_path / "img" / "other.jpg")
    boxes = tmp_path / "boxes.jsonl"
    boxes.write_text(
        "\n".join(
            json.dumps(x)
            for x in [
                {"image": "img/street.png", "box": [150, 100, 380, 190]},
                {"image": "img/street.png", "box": [10, 10, 120, 80], "focal": 400.0},
                {"image": str(tmp_path / "img" / "other.jpg"), "box": [120, 100, 350, 190]},
            ]
        )
        + "\n\n"
    )
    viz = tmp_path / "viz"
    for name in ("out.jsonl", "out.csv"):
        assert (
            main(
                [
                    "predict",
                    "--run",
                    str(run_dir),
                    "--boxes",
                    str(boxes),
                    "--viz",
                    str(viz),
                    "--out",
                    str(tmp_path / name),
                    "--no-progress",
                ]
            )
            == 0
        )
        printed = json.loads(capsys.readouterr().out)
    rows = [json.loads(x) for x in (tmp_path / "out.jsonl").read_text().splitlines()]
    table = list(csv.DictReader((tmp_path / "out.csv").open()))
    assert len(rows) == len(table) == len(printed) == 3
    assert rows[1]["focal"] == 400.0 and rows[0]["focal"] == pytest.approx(default_focal(500, 300))
    for r, t in zip(rows, table):
        assert [float(t[k]) for k in ("x0", "y0", "x1", "y1")] == r["box"]
        for k in ("azimuth_deg", "elevation_deg", "theta_deg", "distance", "confidence", "focal"):
            assert float(t[k]) == pytest.approx(r[k], rel=1e-12), k
        assert np.allclose([[float(t[f"r{i}{j}"]) for j in range(3)] for i in range(3)], r["rotation"], rtol=1e-12)
        assert t["error"] == "" and t["failed"] == "False"
    # one overlay per photo, both of street.png's boxes on it, on the original photo
    assert rows[0]["viz"] == rows[1]["viz"] == str(viz / "street_pose.png")
    assert rows[2]["viz"] == str(viz / "other_pose.png")
    over = np.asarray(Image.open(viz / "street_pose.png"))
    assert over.shape == photo.shape
    yellow = (over[..., 0] == 255) & (over[..., 1] == 220) & (over[..., 2] == 0)
    assert yellow[100, 150:381].mean() > 0.8 and yellow[10, 10:121].mean() > 0.8  # both boxes' top edges
    assert yellow[99].sum() + yellow[101].sum() < 20  # one pixel wide
    red = (over[..., 0] == 255) & (over[..., 1] == 40) & (over[..., 2] == 40)
    green = (over[..., 0] == 40) & (over[..., 1] == 220) & (over[..., 2] == 40)
    assert red.sum() > 100 and green.sum() > 20  # the cuboids, with their green front faces


@pytest.mark.parametrize(
    "argv, match",
    [
        (["IMG", "--boxes", "BOXES"], "not both"),
        (["--box", "0", "0", "10", "10", "--boxes", "BOXES"], "give one"),
        ([], "no images"),
        (["IMG", "--out", "OUT.txt"], ".jsonl or .csv"),
        (["IMG", "--focal", "0"], "--focal"),
        (["MISSING"], "no such file"),
        (["--boxes", "BADBOXES"], "line 2"),
    ],
)
def test_predict_command_refuses_bad_arguments(run_dir, tmp_path, caplog, argv, match):
    img = tmp_path / "x.png"
    Image.new("RGB", (64, 64)).save(img)
    (tmp_path / "boxes.jsonl").write_text(json.dumps({"image": "x.png"}) + "\n")
    (tmp_path / "bad.jsonl").write_text(json.dumps({"image": "x.png"}) + "\n" + '{"box": [1, 2, 3, 4]}\n')
    subs = {
        "IMG": str(img),
        "BOXES": str(tmp_path / "boxes.jsonl"),
        "BADBOXES": str(tmp_path / "bad.jsonl"),
        "OUT.txt": str(tmp_path / "out.txt"),
        "MISSING": str(tmp_path / "missing.png"),
    }
    assert main(["predict", "--run", str(run_dir), *[subs.get(a, a) for a in argv]]) == 2
    assert match in caplog.text
