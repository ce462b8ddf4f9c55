"""``nvsm predict --detect`` (nvsm.predict_detect) with a stand-in detector and run: one job per
object found, best score first, in the photos' order; the detector's score and class on each
record; a photo without objects and an unreadable one get their error records; given boxes are
refused. The stand-in run is :class:`test_predict.FakeRun` (the pose of a crop is its box's x0)."""

from __future__ import annotations

import logging

import pytest
from PIL import Image

from nvsm.configs.detect import DetectConfig
from nvsm.detect import Detection
from nvsm.predict import PhotoJob
from nvsm.predict_detect import detect_jobs, predict_detected
from test_predict import FakeRun


class FakeDetector:
    """Finds the objects listed for a photo's width, best first (as the detector returns them)."""

    def __init__(self, found: dict[int, list[Detection]]):
        self.found, self.config, self.category, self.min_sides = found, DetectConfig(min_score=0.6), "car", []

    def __call__(self, img, min_side):
        self.min_sides.append(min_side)
        return self.found.get(img.size[0], [])


def photos(tmp_path):
    for width in (40, 50, 60):
        Image.new("RGB", (width, 30)).save(tmp_path / f"w{width}.png")
    (tmp_path / "broken.png").write_bytes(b"not an image")
    names = ["w40.png", "broken.png", "w50.png", "w60.png"]
    return [PhotoJob(tmp_path / n, where=n) for n in names]


DETECTOR = {
    40: [Detection((1.0, 0.0, 20.0, 20.0), 0.95, "car"), Detection((2.0, 0.0, 30.0, 20.0), 0.7, "truck")],
    60: [Detection((6.0, 0.0, 40.0, 25.0), 0.8, "car")],
}


def test_detect_jobs_gives_one_job_per_object_and_the_misses(tmp_path, caplog):
    jobs = photos(tmp_path)
    det = FakeDetector(DETECTOR)
    with caplog.at_level(logging.WARNING, logger="nvsm.predict_detect"):
        plan = detect_jobs(det, jobs, progress=False)
    assert det.min_sides == [8.0, 8.0, 8.0]  # MIN_BOX_SIDE; the broken photo never reaches the detector
    assert plan[0] == (
        PhotoJob(jobs[0].image, (1.0, 0.0, 20.0, 20.0), None, "w40.png"),
        {"detector_score": 0.95, "detector_label": "car"},
    )
    assert plan[1][0].box == (2.0, 0.0, 30.0, 20.0) and plan[1][1]["detector_label"] == "truck"
    assert plan[2] == (jobs[1], {})  # unreadable: left for predict_jobs' error record
    miss = f"{jobs[2].image}: no car found by {det.config.detector} (score >= 0.6)"
    assert plan[3] == {"image": str(jobs[2].image), "box": None, "error": miss}
    assert plan[4][0].box == (6.0, 0.0, 40.0, 25.0)
    assert len(plan) == 5 and miss in caplog.text


def test_predict_detected_merges_the_poses_into_the_plan(tmp_path):
    jobs = photos(tmp_path)
    run = FakeRun(batch_size=4)
    records = predict_detected(run, FakeDetector(DETECTOR), jobs, progress=False)
    assert run.batches == [[1.0, 2.0, 6.0]]
    assert [r["image"] for r in records] == [str(jobs[i].image) for i in (0, 0, 1, 2, 3)]
    assert [round(r["azimuth_deg"]) for r in records if "azimuth_deg" in r] == [1, 2, 6]
    assert [r.get("detector_score") for r in records] == [0.95, 0.7, None, None, 0.8]
    assert records[1]["detector_label"] == "truck" and records[1]["box"] == [2.0, 0.0, 30.0, 20.0]
    assert str(jobs[1].image) in records[2]["error"] and "no car found" in records[3]["error"]


def test_boxes_and_the_detector_together_are_refused(tmp_path):
    jobs = photos(tmp_path)
    jobs[2].box = (0, 0, 10, 10)
    with pytest.raises(ValueError, match="w50.png: has a box; the detector finds the boxes"):
        predict_detected(FakeRun(), FakeDetector(DETECTOR), jobs, progress=False)
