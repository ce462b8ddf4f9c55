"""The fast prediction path: one CPU thread for render-and-compare, folders in batches with a progress bar.

Fast: synthetic feature maps of the car cuboid (as tests/test_pose.py) and a randomly initialised run
(as tests/test_api.py); what is checked does not depend on trained weights.
"""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from PIL import Image

import nvsm.pose
from common import make_run, render_photo
from nvsm.api import load_run
from nvsm.geometry import Camera, make_poses
from nvsm.mesh import category_cuboid
from nvsm.pose import PoseConfig, PoseEstimator
from nvsm.predict import jobs_from_paths, predict_jobs
from test_pose import smooth_memory, synthetic_feature_maps


def _case():
    mesh = category_cuboid("car")
    cam = Camera.canonical((128, 336), 0.5).for_stride(8)
    mem = smooth_memory(mesh)
    gt = make_poses(torch.tensor([0.6, 2.5]), torch.tensor([0.1, 0.3]), torch.tensor([0.05, -0.1]), 5.0)
    fm = synthetic_feature_maps(mesh, mem, gt, cam)
    clutter = F.normalize(torch.randn(32, generator=torch.Generator().manual_seed(3)), dim=0)
    return mesh, cam, mem, clutter, fm


SMALL = dict(azimuths=6, elevations_deg=(0.0, 30.0), thetas_deg=(0.0,), steps=10)
"""A small schedule (12 grid poses, 10 steps): the 2-thread reference path is slow on a busy machine."""


@pytest.mark.slow  # seconds on idle cores; the 2-thread reference crawls on a busy machine
def test_one_thread_gives_the_pose_of_the_reference_path(two_threads, monkeypatch):
    """PoseConfig.threads=1 (the default) against threads=None (torch's 2 threads, the path before the
    setting existed): the same grid start and the same refined pose. Only the order of float32
    additions in a few reductions can differ between thread counts (rounding, about 1e-7 relative);
    10 Adam steps of lr <= 0.05 move a parameter by at most 0.5 in total, so 1e-4 bounds what
    rounding can do, and any real difference (another start, a step skipped) is far larger."""
    mesh, cam, mem, clutter, fm = _case()
    seen = []
    real = nvsm.pose.rasterize

    def spy(*a, **k):
        seen.append(torch.get_num_threads())
        return real(*a, **k)

    monkeypatch.setattr(nvsm.pose, "rasterize", spy)
    out = {}
    for threads in (None, 1):
        cfg = PoseConfig(**SMALL, backend="torch", threads=threads)
        est = PoseEstimator(mesh.vertices, mesh.faces, mem, clutter, cam, cfg)
        seen.clear()
        out[threads] = est(fm)
        assert set(seen) == ({2} if threads is None else {1})  # every refinement step ran at that count
        assert torch.get_num_threads() == 2  # restored
    ref, fast = out[None], out[1]
    assert torch.equal(ref.init, fast.init)
    assert (ref.poses - fast.poses).abs().max() < 1e-4
    assert (ref.confidence - fast.confidence).abs().max() < 1e-4


@pytest.fixture(scope="module")
def folder_run(tmp_path_factory):
    run = load_run(make_run(tmp_path_factory.mktemp("speed") / "run"))
    run.pose_config.steps = 10
    folder = tmp_path_factory.mktemp("photos")
    for k, az in enumerate((30.0, 120.0, 250.0)):
        photo = render_photo(run, (90, 230), 1000.0, azimuth_deg=az)
        Image.fromarray(photo).save(folder / f"p{k}.png")
    return run, folder


def _poses(records):
    return np.array([[r["azimuth_deg"], r["elevation_deg"], r["theta_deg"], r["distance"]] for r in records])


def test_folder_batches_give_the_records_of_one_by_one(folder_run):
    """Batched (one batch of 3 through the backbone and the fitting) and one photo at a time: the
    same records. Each image's pose parameters get their own gradient in a batch, so only float32
    rounding of batched convolutions differs; 1e-3 degrees is far below any changed start or step."""
    run, folder = folder_run
    jobs = jobs_from_paths([folder])
    bs = run.pose_config.batch_size
    try:
        batched = predict_jobs(run, jobs, progress=False)
        run.pose_config.batch_size = 1
        single = predict_jobs(run, jobs, progress=False)
    finally:
        run.pose_config.batch_size = bs
    assert [r["image"] for r in batched] == [r["image"] for r in single] == [str(j.image) for j in jobs]
    assert not any("error" in r for r in batched + single)
    assert np.abs(_poses(batched) - _poses(single)).max() < 1e-3
    for b, s in zip(batched, single):
        assert b["box"] == s["box"] and b["failed"] == s["failed"]
        assert math.isclose(b["confidence"], s["confidence"], abs_tol=1e-5)


def test_folder_shows_a_progress_bar_and_photos_per_second(folder_run, capsys, caplog):
    run, folder = folder_run
    with caplog.at_level(logging.INFO, logger="nvsm.predict"):
        records = predict_jobs(run, jobs_from_paths([folder]), progress=True)
    assert len(records) == 3
    err = capsys.readouterr().err
    assert "poses" in err and "3/3" in err and "photo" in err  # tqdm's bar, counting photos
    lines = [r.getMessage() for r in caplog.records if "photos/s" in r.getMessage()]
    assert len(lines) == 1 and lines[0].startswith("3 photos (3 boxes) in ")
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="nvsm.predict"):
        predict_jobs(run, jobs_from_paths([folder / "p0.png"]), progress=True)
    assert not any("photos/s" in r.getMessage() for r in caplog.records)  # one photo: no rate


def test_predict_runs_the_backbone_on_the_runs_threads(folder_run, two_threads, monkeypatch):
    """LoadedRun.threads (default 1) holds for the backbone; ``None`` leaves torch's setting."""
    run, folder = folder_run
    seen = []
    real = run.model.features

    def spy(x):
        seen.append(torch.get_num_threads())
        return real(x)

    monkeypatch.setattr(run.model, "features", spy)
    photo = folder / "p0.png"
    fast = run.predict(photo)
    assert seen == [1] and torch.get_num_threads() == 2
    run.threads = None
    try:
        ref = run.predict(photo)
    finally:
        run.threads = 1
    assert seen == [1, 2]
    assert abs(fast.azimuth - ref.azimuth) < 1e-4 and abs(fast.elevation - ref.elevation) < 1e-4
