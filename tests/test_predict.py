"""``nvsm predict``'s jobs and outputs (nvsm.predict): image folders and boxes files to jobs, the
output path's checks, JSON lines and CSV records, and :func:`predict_jobs` on a stand-in run (its
``prepare`` and ``predict_prepared`` give known poses), so that the record format, the order, the
per-image errors and the batch retry are checked without a model. The command on a real (random)
model is in ``test_api.py``."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from PIL import Image

from nvsm.photo_pose import PosePrediction
from nvsm.predict import CSV_FIELDS, PhotoJob, check_output, jobs_from_paths, predict_jobs, read_boxes, write_results


def image(path: Path, width: int = 40, height: int = 30) -> Path:
    Image.new("RGB", (width, height), (90, 90, 90)).save(path)
    return path


def test_a_folder_gives_its_images_sorted_by_name(tmp_path):
    for name in ("b.PNG", "a.jpg", "c.txt"):
        image(tmp_path / name) if name != "c.txt" else (tmp_path / name).write_text("x")
    (tmp_path / "sub").mkdir()
    image(tmp_path / "sub" / "0.png")  # not recursive
    one = image(tmp_path / "sub" / "1.png")
    jobs = jobs_from_paths([tmp_path, one], box=[1, 2, 30, 20], focal=500)
    assert [j.image.name for j in jobs] == ["a.jpg", "b.PNG", "1.png"]
    assert all(j.box == (1.0, 2.0, 30.0, 20.0) and j.focal == 500 for j in jobs)
    assert jobs[0].where == str(tmp_path / "a.jpg")
    assert jobs_from_paths([one])[0].box is None
    with pytest.raises(ValueError, match="no such file or folder"):
        jobs_from_paths([tmp_path / "missing.png"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="empty: no images"):
        jobs_from_paths([tmp_path / "empty"])


def test_a_boxes_file_gives_one_job_per_line_relative_to_its_folder(tmp_path):
    lines = [
        {"image": "a.png", "box": [0, 0, 10, 10]},
        {"image": "a.png", "box": [5, 5, 20, 20], "focal": 300},
        {"image": str(tmp_path / "abs.png")},
    ]
    boxes = tmp_path / "sub" / "boxes.jsonl"
    boxes.parent.mkdir()
    boxes.write_text("\n".join(json.dumps(x) for x in lines[:2]) + "\n\n" + json.dumps(lines[2]) + "\n")
    jobs = read_boxes(boxes, focal=800)
    assert jobs == [
        PhotoJob(tmp_path / "sub" / "a.png", (0.0, 0.0, 10.0, 10.0), 800.0, f"{boxes}, line 1"),
        PhotoJob(tmp_path / "sub" / "a.png", (5.0, 5.0, 20.0, 20.0), 300.0, f"{boxes}, line 2"),
        PhotoJob(tmp_path / "abs.png", None, 800.0, f"{boxes}, line 4"),
    ]
    assert read_boxes(boxes)[0].focal is None


@pytest.mark.parametrize(
    ("line", "match"),
    [
        ("{not json", "line 2: not JSON"),
        ('["a.png"]', 'line 2: expected {"image"'),
        ('{"image": ""}', 'line 2: expected {"image"'),
        ('{"image": "a.png", "box": [0, 0, 10]}', "line 2: box must be"),
        ('{"image": "a.png", "box": [0, 0, true, 10]}', "line 2: box must be"),
        ('{"image": "a.png", "box": [0, 0, NaN, 10]}', "line 2: box must be"),
        ('{"image": "a.png", "focal": -5}', "line 2: focal must be a positive number"),
    ],
)
def test_a_bad_boxes_line_is_named(tmp_path, line, match):
    boxes = tmp_path / "boxes.jsonl"
    boxes.write_text('{"image": "ok.png"}\n' + line + "\n")
    with pytest.raises(ValueError, match=match):
        read_boxes(boxes)


def test_an_empty_or_unreadable_boxes_file_is_refused(tmp_path):
    (tmp_path / "empty.jsonl").write_text("\n \n")
    with pytest.raises(ValueError, match="no boxes"):
        read_boxes(tmp_path / "empty.jsonl")
    with pytest.raises(ValueError, match="cannot read the boxes file"):
        read_boxes(tmp_path / "missing.jsonl")


def test_check_output_refuses_before_any_work(tmp_path):
    assert check_output(None) is None
    assert check_output(tmp_path / "new" / "out.CSV") == tmp_path / "new" / "out.CSV"
    assert (tmp_path / "new").is_dir()  # its folder made
    with pytest.raises(ValueError, match="must end in .jsonl or .csv"):
        check_output(tmp_path / "out.json")
    (tmp_path / "dir.jsonl").mkdir()
    with pytest.raises(ValueError, match="is a folder"):
        check_output(tmp_path / "dir.jsonl")
    (tmp_path / "file").write_text("")
    with pytest.raises(ValueError, match="cannot create its folder"):
        check_output(tmp_path / "file" / "out.jsonl")


def prediction(box, azimuth_deg: float) -> PosePrediction:
    return PosePrediction(
        azimuth=math.radians(azimuth_deg),
        elevation=0.1,
        theta=0.0,
        distance=7.5,
        confidence=0.8,
        failed=False,
        rotation=np.arange(9.0).reshape(3, 3),
        box=tuple(box),
        focal=500.0,
        image_size=(30, 40),
        crop_distance=5.0,
        crop_scale=1.0,
    )


class FakeRun:
    """A stand-in :class:`~nvsm.api.LoadedRun`: ``prepare`` checks the box against the image, the
    pose of a crop is its box's ``x0`` as azimuth in degrees; ``fail`` holds the ``x0`` of crops whose
    pose estimation raises (a whole batch holding one fails, as a batched model would)."""

    def __init__(self, batch_size: int = 2, fail: tuple[float, ...] = ()):
        self.pose_config = SimpleNamespace(batch_size=batch_size)
        self.fail, self.batches, self.images_read = fail, [], 0

    def prepare(self, img, box, focal):
        box = box or (0.0, 0.0, float(img.size[0]), float(img.size[1]))
        if box[2] > img.size[0]:
            raise ValueError(f"box {list(box)}: outside the image")
        return box

    def predict_prepared(self, prepared, device):
        if device == "tpu":
            raise ValueError("device 'tpu': not available")
        self.batches.append([b[0] for b in prepared])
        if any(b[0] in self.fail for b in prepared):
            raise RuntimeError("NaN in the features")
        return [prediction(b, b[0]) for b in prepared]


def test_predict_jobs_keeps_order_and_gives_each_failure_its_own_record(tmp_path):
    a, b = image(tmp_path / "a.png"), image(tmp_path / "b.png")
    (tmp_path / "broken.png").write_bytes(b"\x89PNG broken")
    jobs = [
        PhotoJob(a, (1, 0, 20, 20)),
        PhotoJob(tmp_path / "broken.png", (2, 0, 20, 20)),
        PhotoJob(a, (3, 0, 99, 20)),  # outside the image
        PhotoJob(b, (4, 0, 20, 20)),
        PhotoJob(b, None),
    ]
    run = FakeRun(batch_size=2)
    records = predict_jobs(run, jobs, progress=False)
    assert [r["image"] for r in records] == [str(j.image) for j in jobs]
    assert run.batches == [[1, 4], [0]]  # the good crops, two at a time
    assert [round(r.get("azimuth_deg", -1)) for r in records] == [1, -1, -1, 4, 0]
    assert records[0]["box"] == [1, 0, 20, 20] and records[0]["rotation"] == np.arange(9.0).reshape(3, 3).tolist()
    assert records[4]["box"] == [0.0, 0.0, 40.0, 30.0] and records[4]["image_size"] == [30, 40]
    assert str(tmp_path / "broken.png") in records[1]["error"] and "azimuth_deg" not in records[1]
    assert records[2]["error"].startswith(f"{a}: box [3, 0, 99, 20]: outside")
    assert all("prediction" not in r for r in records)  # the objects are not part of the records


def test_a_failed_batch_is_retried_crop_by_crop(tmp_path, caplog):
    a = image(tmp_path / "a.png")
    jobs = [PhotoJob(a, (x, 0, 20, 20)) for x in (1, 2, 3)]
    run = FakeRun(batch_size=3, fail=(2,))
    records = predict_jobs(run, jobs, progress=False)
    assert run.batches == [[1, 2, 3], [1], [2], [3]]
    assert [r.get("azimuth_deg") is not None for r in records] == [True, False, True]
    assert records[1]["error"] == f"{a}: pose estimation failed (NaN in the features)"
    with pytest.raises(ValueError, match="device 'tpu'"):  # a bad device is not retried
        predict_jobs(FakeRun(), jobs, device="tpu", progress=False)


def test_records_as_json_lines_and_csv(tmp_path):
    ok = {"image": "a.png", **prediction((1, 2, 30, 20), 90.0).to_dict(), "detector_score": 0.9}
    bad = {"image": "b.png", "box": None, "error": "b.png: unreadable"}
    lines = write_results([ok, bad], tmp_path / "out.jsonl").read_text().splitlines()
    assert [json.loads(x) for x in lines] == [json.loads(json.dumps(ok)), bad]
    with write_results([ok, bad], tmp_path / "out.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == list(CSV_FIELDS)
    assert (rows[0]["x0"], rows[0]["y1"], rows[0]["azimuth_deg"]) == ("1", "20", "90.0")
    assert (rows[0]["r01"], rows[0]["r22"], rows[0]["detector_score"], rows[0]["error"]) == ("1.0", "8.0", "0.9", "")
    assert (rows[1]["image"], rows[1]["x0"], rows[1]["azimuth_deg"], rows[1]["error"]) == (
        "b.png",
        "",
        "",
        bad["error"],
    )
