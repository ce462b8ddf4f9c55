"""nvsm.detect and ``nvsm predict --detect``: objects found by a torchvision detector, then their poses.

No download: the detectors are torchvision's networks with random weights (``weights=None,
weights_backbone=None``); "trained" weights are a state_dict saved by the test whose box head is
biased towards COCO's ``car`` (so every proposal scores as a car, with a known softmax score), and
the download is replaced by a function that records what it was asked for.
"""

from __future__ import annotations

import json
import math
import urllib.error
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from common import make_run, render_photo
from nvsm import detect
from nvsm.api import load_run
from nvsm.cli import main
from nvsm.detect import (
    COCO_CLASSES,
    DETECTORS,
    DetectConfig,
    Detection,
    Detector,
    DetectorWeightsError,
    build_detector,
    cached_weights_path,
    weights_file,
    weights_url,
)
from nvsm.io import downloads

CAR_BIAS = 8.0
"""Added to the box head's ``car`` logit: its softmax over 91 near-zero logits is about 0.97."""


@pytest.fixture(scope="module")
def car_weights(tmp_path_factory) -> Path:
    """A fake weights file of the default detector: random weights, every box scored a car."""
    torch.manual_seed(0)
    model = build_detector(DetectConfig(), weights=False)
    with torch.no_grad():
        model.roi_heads.box_predictor.cls_score.bias[3] += CAR_BIAS  # COCO label 3: car
    path = tmp_path_factory.mktemp("det") / "car_detector.pth"
    torch.save(model.state_dict(), path)
    return path


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    return make_run(tmp_path_factory.mktemp("detect") / "run")


@pytest.fixture(scope="module")
def run(run_dir):
    r = load_run(run_dir)
    r.pose_config.steps = 5
    return r


def photo(seed: int = 0, size=(240, 320)) -> Image.Image:
    return Image.fromarray(np.random.default_rng(seed).integers(0, 256, (*size, 3), dtype=np.uint8))


def test_every_registered_detector_is_torchvisions_and_knows_the_mapped_classes():
    """A misspelt model name or COCO class in the tables fails here."""
    from torchvision.models import get_model_builder, get_model_weights

    for name in DETECTORS:
        get_model_builder(name)
        names = get_model_weights(name).DEFAULT.meta["categories"]
        for category, classes in COCO_CLASSES.items():
            assert set(classes) <= set(names), (name, category)
        assert weights_url(name).startswith("https://download.pytorch.org/models/")


def test_a_detector_loads_a_weights_file_and_keeps_the_categorys_objects(car_weights):
    """Known answer: with the car-biased head every kept object is a car scoring the head's softmax
    (all other logits near 0, so about e^8 / (e^8 + 90)); boxes lie in the photo; at most max_objects."""
    cfg = DetectConfig(detector_weights=str(car_weights), min_score=0.5, max_objects=3)
    cars = Detector(cfg, "car").load()
    found = cars(photo(), min_side=8.0)
    assert len(found) == 3
    assert all(d.label == "car" for d in found)
    assert [d.score for d in found] == sorted((d.score for d in found), reverse=True)
    expected = math.exp(CAR_BIAS) / (math.exp(CAR_BIAS) + 90)
    assert all(abs(d.score - expected) < 0.05 for d in found)
    for d in found:
        x0, y0, x1, y1 = d.box
        assert 0 <= x0 < x1 <= 320 and 0 <= y0 < y1 <= 240 and min(x1 - x0, y1 - y0) >= 8.0
    # the same network finds no aeroplane (its COCO class scores about 1/(e^8 + 90)) ...
    planes = Detector(cfg, "aeroplane")
    planes._model = cars._model  # one network for both (building one takes seconds)
    assert planes(photo()) == []
    # ... and a threshold above the car score keeps no car
    cars.config = DetectConfig(detector_weights=str(car_weights), min_score=0.99)
    assert cars(photo()) == []


def test_weights_of_another_network_or_a_missing_file_are_refused(tmp_path):
    bad = tmp_path / "other.pth"
    torch.save({"conv.weight": torch.zeros(1)}, bad)
    with pytest.raises(DetectorWeightsError, match=r"other\.pth: not the weights of fasterrcnn_mobilenet_v3_large_fpn"):
        Detector(DetectConfig(detector_weights=str(bad))).load()
    with pytest.raises(DetectorWeightsError, match=r"--detector-weights .*missing\.pth: no such file"):
        Detector(DetectConfig(detector_weights=str(tmp_path / "missing.pth"))).load()
    with pytest.raises(ValueError, match="category 'sheep': no COCO class"):
        Detector(DetectConfig(), "sheep")
    with pytest.raises(ValueError, match="DetectConfig.detector: must be one of"):
        DetectConfig(detector="yolo")


def test_the_download_goes_to_the_torch_cache_once(tmp_path, monkeypatch, car_weights):
    """Up to the download itself: the URL torchvision gives, into $TORCH_HOME's hub checkpoints, once."""
    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(tmp_path / "hub"))
    asked = []

    def fake_download(url: str, path: Path) -> None:
        asked.append((url, path))
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(car_weights.read_bytes())

    monkeypatch.setattr(detect, "download_weights", fake_download)
    cfg = DetectConfig()
    want = tmp_path / "hub" / "checkpoints" / "fasterrcnn_mobilenet_v3_large_fpn-fb6a3cc7.pth"
    assert cached_weights_path(cfg.detector) == want
    assert weights_file(cfg) == want
    assert asked == [(weights_url(cfg.detector), want)]
    Detector(cfg).load()  # the cached file now: no second download
    assert len(asked) == 1


def test_without_network_one_line_says_how_to_get_the_weights(tmp_path, monkeypatch, run_dir, caplog):
    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(tmp_path / "hub"))

    def offline(url, dst, hash_prefix=None, progress=True):
        raise urllib.error.URLError("Name or service not known")

    monkeypatch.setattr(torch.hub, "download_url_to_file", offline)
    with pytest.raises(DetectorWeightsError) as err:
        Detector(DetectConfig()).load()
    msg = str(err.value)
    assert "\n" not in msg and weights_url(DetectConfig().detector) in msg
    assert "--detector-weights FILE" in msg and "--box" in msg and "Name or service not known" in msg
    img = tmp_path / "x.png"
    photo().save(img)
    assert main(["predict", "--run", str(run_dir), str(img), "--detect", "--no-progress"]) == 2
    assert "--detector-weights FILE" in caplog.text and "Traceback" not in caplog.text


def test_a_box_by_hand_and_the_same_box_found_by_a_detector_give_the_same_pose(run):
    """The detector only chooses the box: the pose is the one predicted for that box given by hand."""
    img = np.zeros((300, 500, 3), np.uint8)
    img[100:190, 150:380] = render_photo(run, (90, 230), 1000.0)
    box = (150.0, 100.0, 380.0, 190.0)
    run.detector = lambda image, min_side=0.0: [Detection(box, 0.9, "car")]
    try:
        (found,) = run.predict(img, box="detect", focal=900.0)
        by_hand = run.predict(img, box=box, focal=900.0)
    finally:
        run.detector = None
    for k in ("azimuth", "elevation", "theta", "distance", "confidence", "failed", "box", "focal"):
        assert getattr(found, k) == getattr(by_hand, k), k
    assert np.array_equal(found.rotation, by_hand.rotation)
    assert (found.score, found.label, by_hand.score) == (0.9, "car", None)
    rec = found.to_dict()
    assert (rec["detector_score"], rec["detector_label"]) == (0.9, "car") and "detector_score" not in by_hand.to_dict()
    with pytest.raises(ValueError, match="'detect'"):
        run.predict(img, box="find")


def test_predict_command_detect_gives_one_record_per_object_and_draws_them(run_dir, car_weights, tmp_path, capsys):
    """Three objects of one photo, a photo where nothing is found, the overlay of all three."""
    folder = tmp_path / "photos"
    folder.mkdir()
    photo(0).save(folder / "a.png")
    Image.new("RGB", (4, 4)).save(folder / "b_tiny.png")  # every box under 8 pixels: nothing found
    argv = ["predict", "--run", str(run_dir), str(folder), "--detect", "--detector-weights", str(car_weights)]
    rc = main([*argv, "--max-objects", "3", "--viz", str(tmp_path / "viz"), "--no-progress"])
    assert rc == 1  # the photo without objects
    recs = json.loads(capsys.readouterr().out)
    assert [Path(r["image"]).name for r in recs] == ["a.png"] * 3 + ["b_tiny.png"]
    for r in recs[:3]:
        assert r["detector_label"] == "car" and r["detector_score"] > 0.5 and 0 <= r["azimuth_deg"] < 360
        assert r["viz"] == str(tmp_path / "viz" / "a_pose.png")
    assert len({tuple(r["box"]) for r in recs[:3]}) == 3
    assert recs[3]["box"] is None and "no car found" in recs[3]["error"]
    assert Image.open(tmp_path / "viz" / "a_pose.png").size == (320, 240)


@pytest.mark.parametrize(
    "extra, match",
    [
        (["--min-score", "0.3"], "--min-score: only with --detect"),
        (["--detect", "--box", "0", "0", "50", "50"], "give --detect or --box/--boxes, not both"),
    ],
)
def test_predict_command_refuses_mixed_detection_options(run_dir, tmp_path, caplog, extra, match):
    img = tmp_path / "x.png"
    photo().save(img)
    assert main(["predict", "--run", str(run_dir), str(img), *extra]) == 2
    assert match in caplog.text


@pytest.fixture
def stalled_url():
    """The URL of a local server that takes the connection and never answers (hung up after 3 s,
    so that code without a timeout fails instead of hanging)."""
    import socket
    import threading

    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(4)  # connections wait in the backlog: connected, never answered
    guard = threading.Timer(3.0, server.close)
    guard.start()
    yield f"http://127.0.0.1:{server.getsockname()[1]}/fasterrcnn_mobilenet_v3_large_fpn-fb6a3cc7.pth"
    guard.cancel()
    server.close()


def test_a_stalled_download_gives_up_after_the_timeout_in_one_line(tmp_path, monkeypatch, stalled_url):
    """A server (or a firewall that drops packets) that never answers: the download gives up after
    ``DOWNLOAD_TIMEOUT`` seconds, with one line naming the URL, where to put the file and the
    timeout; the process's socket timeout is restored."""
    import socket
    import time

    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(tmp_path / "hub"))
    monkeypatch.setattr(detect, "weights_url", lambda name: stalled_url)
    monkeypatch.setattr(downloads, "DOWNLOAD_TIMEOUT", 0.2)
    before = socket.getdefaulttimeout()
    start = time.monotonic()
    with pytest.raises(DetectorWeightsError) as err:
        weights_file(DetectConfig())
    assert time.monotonic() - start < 2.0
    msg = str(err.value)
    want = tmp_path / "hub" / "checkpoints" / "fasterrcnn_mobilenet_v3_large_fpn-fb6a3cc7.pth"
    assert "\n" not in msg and stalled_url in msg and str(want) in msg and "0.2 s" in msg
    assert socket.getdefaulttimeout() == before and not list(want.parent.glob("*"))


def test_download_timeout_scope_restores_the_socket_timeout():
    import socket

    before = socket.getdefaulttimeout()
    with pytest.raises(KeyError), detect.download_timeout(0.5):
        assert socket.getdefaulttimeout() == 0.5
        raise KeyError("inside")
    assert socket.getdefaulttimeout() == before
    with pytest.raises(ValueError, match="positive"), detect.download_timeout(0):
        pass


def test_a_timeout_is_told_from_other_network_errors():
    """Stalled while connecting (urllib wraps the timeout) or while reading: a timeout; else not."""
    assert detect.is_timeout(urllib.error.URLError(TimeoutError("timed out")))
    assert detect.is_timeout(TimeoutError("The read operation timed out"))
    assert not detect.is_timeout(urllib.error.URLError("Name or service not known"))
    assert not detect.is_timeout(ConnectionResetError(104, "Connection reset by peer"))
