"""NVSM: synthesis of known features, matching with a known best match, pseudo-label selection,
the round schedule, and full EM rounds (with resume and bad input) on a tiny procedural dataset."""

import json
import logging
import math

import pytest
import torch
import torch.nn.functional as F

from common import tiny_synth_config, tiny_train_config, tiny_train_kwargs
from nvsm.cli import main
from nvsm.data.format import Dataset
from nvsm.data.synth import build_synth
from nvsm.geometry import Camera, make_poses, pose_error
from nvsm.mesh import make_cuboid
from nvsm.model import PoseModel
from nvsm.nvsm import (
    NVSMConfig,
    anchor_mesh_features,
    azimuth_offsets,
    coverage_range_deg,
    match_scores,
    range_schedule,
    score_poses,
    synthesis_poses,
    synthesize_views,
    train_nvsm,
)
from nvsm.render import render_features


@pytest.fixture(scope="module")
def scene():
    mesh = make_cuboid((-0.22, 0.22), (-0.5, 0.5), (0.0, 0.3), n_vertices=400)
    crop = Camera(750.0, (64, 168))
    grid = crop.for_stride(8)
    g = torch.Generator().manual_seed(0)
    w = torch.randn(3, 16, generator=g) * 3.0
    sigma = F.normalize(
        torch.cat([torch.sin(mesh.vertices @ w), torch.cos(mesh.vertices @ w)], 1), dim=1
    )  # smooth, distinct
    return mesh, crop, grid, sigma


def test_offsets_and_synthesis_poses():
    assert torch.allclose(azimuth_offsets(20, 10), torch.tensor([-20.0, -10, 0, 10, 20], dtype=torch.float64).deg2rad())
    assert azimuth_offsets(5, 10).numel() == 1
    full = azimuth_offsets(180, 10)
    assert full.numel() == 36 and len(set(torch.remainder(full, 2 * math.pi).round(decimals=6).tolist())) == 36
    anchors = make_poses(torch.tensor([0.1, 3.0]), torch.tensor([0.2, 0.0]), torch.tensor([0.05, 0.0]), 5.0)
    poses, idx = synthesis_poses(anchors, 10, 10, elevation_offsets_deg=(-10.0, 0.0))
    assert poses.shape == (2 * 2 * 3, 4) and idx.tolist() == [0] * 6 + [1] * 6
    assert torch.allclose(poses[idx == 0][:, 2], torch.tensor(0.05))  # theta is the anchor's
    with pytest.raises(ValueError, match="step_deg"):
        azimuth_offsets(10, 0)


def test_schedule_and_coverage():
    az = torch.tensor([0.0, 90.0, 180.0, 270.0]).deg2rad()
    assert coverage_range_deg(az) == pytest.approx(45.0)
    assert range_schedule(NVSMConfig(), 45.0) == [10.0, 20.0, 30.0, 40.0, 180.0, 180.0, 180.0]
    assert range_schedule(NVSMConfig(rounds=2), 45.0) == [10.0, 20.0]
    # anchors all alike: half the circle must be bridged
    assert coverage_range_deg(torch.zeros(3)) == pytest.approx(180.0)
    with pytest.raises(ValueError, match="region"):
        NVSMConfig(region="everywhere")
    assert NVSMConfig(imagenet_strides=[16, 32]).imagenet_strides == (16, 32)
    for bad in ((), (4,), (16, 16)):
        with pytest.raises(ValueError, match="imagenet_strides"):
            NVSMConfig(imagenet_strides=bad)


def test_synthesis_of_known_features(scene):
    mesh, crop, grid, sigma = scene
    pose = make_poses(torch.tensor([0.7]), torch.tensor([0.3]), torch.tensor([0.1]), 5.0)
    ren = render_features(mesh.vertices, mesh.faces, sigma, pose, grid, backend="torch")
    fmap = F.normalize(ren.features.permute(0, 3, 1, 2), dim=1)  # an "image" whose features are the rendered ones
    # eq. 1: sampling the map at the visible vertices recovers their features
    est, seen = anchor_mesh_features(fmap, pose, torch.tensor([[84.0, 32.0]]), mesh, crop, 8, backend="torch")
    vis = seen > 0
    assert vis.sum() > 50 and (~vis).sum() > 50  # a view sees part of the cuboid only
    cos = (est[vis] * sigma[vis]).sum(1)
    assert cos.median() > 0.9
    assert torch.all(est[~vis] == 0)
    # eq. 2: synthesizing the known features at the pose reproduces the rendering (unit per cell)
    views = synthesize_views(mesh.vertices, mesh.faces, sigma, pose, grid, backend="torch")
    assert views.features.shape == (1, 8, 21, 32) and views.mask.sum() == ren.mask.sum()
    ref = F.normalize(ren.features, dim=-1)
    assert torch.allclose(views.features[views.mask], ref[views.mask], atol=1e-5)
    # unseen vertices are never drawn: synthesizing est at the opposite side covers few cells
    back = make_poses(torch.tensor([0.7 + math.pi]), torch.tensor([0.3]), torch.tensor([0.1]), 5.0)
    vb = synthesize_views(mesh.vertices, mesh.faces, est, back, grid, backend="torch")
    assert vb.mask.sum() < 0.6 * views.mask.sum()


def test_matching_known_best_match(scene):
    mesh, crop, grid, sigma = scene
    az = torch.tensor([0.0, 1.0, 2.0, 3.0, 4.0])
    poses = make_poses(az, torch.full((5,), 0.2), torch.zeros(5), 5.0)
    ren = render_features(mesh.vertices, mesh.faces, sigma, poses, grid, backend="torch")
    noise = 0.3 * torch.randn(ren.features.shape, generator=torch.Generator().manual_seed(1))
    pool = F.normalize(ren.features.permute(0, 3, 1, 2) + noise.permute(0, 3, 1, 2), dim=1)
    views = synthesize_views(mesh.vertices, mesh.faces, sigma, poses[[3, 1]], grid, backend="torch")
    s = match_scores(views, pool)
    assert s.shape == (2, 5) and s.argmax(1).tolist() == [3, 1]
    full = match_scores(views, pool, region="full")
    assert torch.all(full.abs() <= s.abs() + 1e-6)  # the same sums over more cells
    assert torch.allclose(
        score_poses(mesh.vertices, mesh.faces, sigma, poses[[3, 1]], grid, pool, chunk=1, backend="torch"), s, atol=1e-5
    )
    with pytest.raises(ValueError, match="region"):
        match_scores(views, pool, region="all")
    with pytest.raises(ValueError, match="fmaps"):
        match_scores(views, pool[:, :8])


def tcfg(data, **kw):
    return tiny_train_config(data, **{"method": "nvsm", "shots": 3, **kw})


@pytest.mark.slow
def test_em_rounds_resume_and_eval(tiny_data, tmp_path):
    ncfg = NVSMConfig(rounds=1, steps_per_round=2, elevation_offsets_deg=(0.0,))
    run = train_nvsm(tcfg(tiny_data), ncfg, tmp_path / "run", progress=False)
    for f in ("config.json", "checkpoint.pt", "model.pt", "em_log.jsonl", "em.png", "rounds/round_01.json"):
        assert (run / f).exists(), f
    rows = [json.loads(x) for x in (run / "em_log.jsonl").read_text().splitlines()]
    assert len(rows) == 1 and rows[0]["features"] == "imagenet" and rows[0]["pool"] == 9
    assert 1 <= rows[0]["n_pseudo"] <= 9
    pl = json.loads((run / "rounds" / "round_01.json").read_text())["pseudo_labels"]
    assert len(pl) == rows[0]["n_pseudo"] and all(len(p["pose"]) == 4 for p in pl)
    # the round's pseudo-label accuracy is that of its pseudo-labels against the pool's ground truth
    truth = Dataset(tiny_data).split("car", "train").by_id()
    err = torch.rad2deg(
        pose_error(torch.tensor([p["pose"] for p in pl]), torch.tensor([truth[p["id"]].pose for p in pl]))
    )
    assert torch.allclose(err, torch.tensor([p["error_deg"] for p in pl], dtype=torch.float64), atol=1e-4)
    assert rows[0]["pseudo_acc_pi_6"] == pytest.approx(float((err < 30.0).double().mean()))
    anchors = set(json.loads((run / "config.json").read_text())["anchors"])
    assert len(anchors) == 3 and not anchors & {p["id"] for p in pl}  # labelled images are never pseudo-labelled
    model, ck = PoseModel.load(run / "model.pt", method="nvsm")
    assert ck["rounds_done"] == 1 and model.memory.count.sum() > 0
    # resume with more rounds: round 2 uses the trained features and the learned vertex bank
    train_nvsm(
        tcfg(tiny_data), NVSMConfig(rounds=2, steps_per_round=2, elevation_offsets_deg=(0.0,)), run, progress=False
    )
    rows = [json.loads(x) for x in (run / "em_log.jsonl").read_text().splitlines()]
    assert [r["round"] for r in rows] == [1, 2] and rows[1]["features"] == "trained"
    with pytest.raises(ValueError, match="different configuration"):
        train_nvsm(tcfg(tiny_data, lr=1e-2), NVSMConfig(rounds=3, steps_per_round=2), run, progress=False)
    # nvsm eval works on the run exactly as on NeMo's
    assert main(["eval", "--run", str(run), "--data", str(tiny_data), "--steps", "2", "--no-progress"]) == 0


def test_em_warmup_on_labels(tiny_data, tmp_path):
    with pytest.raises(ValueError, match="warmup_steps"):
        NVSMConfig(warmup_steps=-1)
    base = dict(rounds=1, steps_per_round=2, elevation_offsets_deg=(0.0,))
    plain = train_nvsm(tcfg(tiny_data), NVSMConfig(**base), tmp_path / "plain", progress=False)
    warm = train_nvsm(
        tcfg(tiny_data), NVSMConfig(**base, warmup_steps=3, initial_features="model"), tmp_path / "warm", progress=False
    )
    # the warm-up trained (the vertex bank saw 3 more batches) and round 1 matched with the model's features
    n_plain = PoseModel.load(plain / "model.pt")[0].memory.count.sum()
    n_warm = PoseModel.load(warm / "model.pt")[0].memory.count.sum()
    assert n_warm > n_plain
    row = json.loads((warm / "em_log.jsonl").read_text().splitlines()[0])
    assert row["features"] == "trained" and row["warmup_steps"] == 3
    assert json.loads((warm / "config.json").read_text())["nvsm"]["warmup_steps"] == 3


def test_em_warmup_is_not_redone_on_resume_and_the_resumed_run_is_the_uninterrupted_one(
    tiny_data, tmp_path, monkeypatch
):
    import nvsm.nvsm.em  # the M-step (nvsm.nvsm.em.m_step) calls train_pass

    real, calls = nvsm.nvsm.em.train_pass, []

    def stop_in_round_1(*a, **kw):
        calls.append(a[-2] if len(a) > 7 else kw.get("desc"))
        if len(calls) == 2:
            raise RuntimeError("stopped")
        return real(*a, **kw)

    monkeypatch.setattr(nvsm.nvsm.em, "train_pass", stop_in_round_1)
    ncfg = NVSMConfig(
        rounds=1, steps_per_round=2, elevation_offsets_deg=(0.0,), warmup_steps=2, initial_features="model"
    )
    with pytest.raises(RuntimeError, match="stopped"):
        train_nvsm(tcfg(tiny_data), ncfg, tmp_path / "run", progress=False)
    assert torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=False)["warmed_up"]
    calls.clear()
    train_nvsm(tcfg(tiny_data), ncfg, tmp_path / "run", progress=False)
    assert len(calls) == 1 and "round 1" in str(calls[0])  # round 1's training only, no second warm-up
    # and the resumed run is the uninterrupted one: weights and pseudo-labels equal
    monkeypatch.setattr(nvsm.nvsm.em, "train_pass", real)
    whole = train_nvsm(tcfg(tiny_data), ncfg, tmp_path / "whole", progress=False)
    a, b = (torch.load(p / "model.pt", weights_only=False)["state"] for p in (whole, tmp_path / "run"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    labels = [
        json.loads((p / "rounds" / "round_01.json").read_text())["pseudo_labels"] for p in (whole, tmp_path / "run")
    ]
    assert labels[0] == labels[1] and labels[0]


def test_em_bad_input(tiny_data, tmp_path, caplog):
    with pytest.raises(ValueError, match="--shots"):
        train_nvsm(tcfg(tiny_data, shots=None), NVSMConfig(rounds=1), tmp_path / "a", progress=False)
    with pytest.raises(ValueError, match="shots"):
        train_nvsm(tcfg(tiny_data, shots=12), NVSMConfig(rounds=1), tmp_path / "b", progress=False)
    # a broken unlabelled image is left out with a warning, and the run goes on
    import shutil

    broken = tmp_path / "broken"
    shutil.copytree(tiny_data, broken)
    split = Dataset(broken).split("car", "train")
    from nvsm.data.splits import select_records

    anchors = {r.id for r in select_records(split, 3, 0)}
    victim = next(r for r in split.records if r.id not in anchors)
    split.image_path(victim).write_bytes(b"not a jpeg")
    with caplog.at_level(logging.WARNING, logger="nvsm.nvsm"):
        run = train_nvsm(
            tcfg(broken),
            NVSMConfig(rounds=1, steps_per_round=1, elevation_offsets_deg=(0.0,)),
            tmp_path / "c",
            progress=False,
        )
    assert "cannot be read" in caplog.text and victim.id in (run / "unreadable.txt").read_text()
    assert json.loads((run / "config.json").read_text())["pool_size"] == 8
    # the command reports errors instead of raising
    assert (
        main(
            [
                "train",
                "--method",
                "nvsm",
                "--data",
                str(tiny_data),
                "--category",
                "car",
                "--out",
                str(tmp_path / "d"),
                "--no-progress",
            ]
        )
        == 2
    )


@pytest.fixture(scope="module")
def demo_data(tmp_path_factory):
    """The demo's matching retrieves the top 3 of the test images at level 0 for each anchor: it needs
    4 or more of them, and the session dataset has 3. This one has 5 (data seed 2)."""
    return build_synth(tmp_path_factory.mktemp("demo") / "ds", tiny_synth_config(n_test=5, seed=2), progress=False)


@pytest.mark.slow
def test_demo_pipeline_tiny(demo_data, tmp_path):
    from nvsm.demo import DemoProfile, run_demo

    tiny = DemoProfile(
        "tiny",
        12,
        2,
        nemo_steps=2,
        nvsm_rounds=1,
        nvsm_steps_per_round=2,
        eval_levels=(0,),
        matching_anchors=2,
        train_kwargs=tiny_train_kwargs(),
        nvsm_kwargs=dict(elevation_offsets_deg=(0.0,)),
    )
    report = run_demo(tmp_path / "demo", data=demo_data, shots=3, progress=False, profile=tiny)
    text = report.read_text()
    assert "| NVSM |" in text and "| NeMo |" in text and "NVSM - NeMo at L0" in text
    for f in (
        "matching.png",
        "overlays.png",
        "pca.png",
        "nvsm/em.png",
        "nemo/eval_test.json",
        "nvsm/eval_test.json",
        "times.json",
    ):
        assert (tmp_path / "demo" / f).exists(), f
    mq = json.loads((tmp_path / "demo" / "matching.json").read_text())
    assert (
        set(mq["curves"]) == {"ImageNet features", "NeMo, 3 labels", "NVSM, 3 labels"}
        and len(mq["curves"]["ImageNet features"]) == 13
    )
    # a second call reuses everything and rewrites the same report
    assert (
        run_demo(tmp_path / "demo", data=demo_data, shots=3, progress=False, profile=tiny)
        .read_text()
        .split("## Machine")[0]
        == text.split("## Machine")[0]
    )


def test_round_views_grid_for_many_anchors():
    """Few anchors: the anchor-centred views (the paper); very many at full range: the fixed grid."""
    from nvsm.nvsm import NVSMConfig, grid_poses, round_views, synthesis_poses

    g = grid_poses(10.0, (0.0, 10.0, 20.0, 30.0))
    assert g.shape == (144, 4)
    assert torch.allclose(g[:4, 1], torch.tensor([0.0, 10.0, 20.0, 30.0]).deg2rad())
    assert sorted({round(math.degrees(a)) % 360 for a in g[:, 0].tolist()}) == list(range(0, 360, 10))
    assert torch.all(g[:, 2] == 0) and torch.all(g[:, 3] == 5)
    ncfg = NVSMConfig()
    few = torch.tensor([[0.3, 0.2, 0.0, 5.0]] * 14)
    views, grid = round_views(few, 180.0, ncfg)
    assert not grid and torch.equal(views, synthesis_poses(few, 180.0, 10.0, ncfg.elevation_offsets_deg)[0])
    many = few.repeat(100, 1)  # 1400 anchor views x 36 x 5 > 20000
    views, grid = round_views(many, 180.0, ncfg)
    assert grid and views.shape == (144, 4)
    views, grid = round_views(many, 20.0, ncfg)  # not yet the whole circle: anchor-centred
    assert not grid and views.shape[0] == 1400 * 5 * 5
    with pytest.raises(ValueError, match="grid_elevations_deg"):
        NVSMConfig(grid_elevations_deg=())


def test_fit_anchors_is_eq7_on_imagenet_features(tiny_data, tmp_path):
    """The anchors method: features are the trunk's ImageNet maps (152 channels at strides 8+16), the
    vertex bank is eq. 7's mean over the labelled views (mirrored ones included), the clutter bank
    holds background cells, and the run evaluates like any other."""
    from nvsm.data.images import PoseImages
    from nvsm.data.splits import select_records
    from nvsm.evaluation import evaluate, extract
    from nvsm.model import PoseModel
    from nvsm.nvsm import anchor_mesh_features, anchor_views, fit_anchors
    from nvsm.pose import PoseConfig

    cfg = tcfg(tiny_data, shots=None, method="anchors")
    run = fit_anchors(cfg, tmp_path / "anch", progress=False)
    model, ck = PoseModel.load(run / "model.pt")
    model.eval()
    assert ck["method"] == "anchors" and model.config.feature_source == "imagenet"
    assert model.config.feature_dim == 152 and model.memory.features.shape == (model.mesh.n_vertices, 152)
    split = Dataset(tiny_data).split("car", "train")
    recs = select_records(split, None, 0)
    x = torch.stack([PoseImages(split, recs)[i][0] for i in range(3)])
    assert torch.allclose(model.features(x), model.backbone.pretrained_features(x, (8, 16)), atol=1e-6)
    data = PoseImages(split, recs)
    fa = torch.cat([extract(model.features, data), extract(model.features, data, flip=True)])
    poses, principal = anchor_views(recs, True)
    sigma, seen = anchor_mesh_features(fa, poses, principal, model.mesh, model.crop_camera(), model.stride)
    assert torch.equal(model.memory.count, seen) and (seen > 0).any()
    assert torch.allclose(model.memory.features[seen > 0], sigma[seen > 0], atol=1e-5)
    assert 0 < int(model.clutter.filled) <= model.config.clutter_size
    test = Dataset(tiny_data).split("car", "test")
    res = evaluate(model, test, PoseConfig(steps=2), progress=False)
    assert res["n_images"] == len(test.records) and not res["failed"] and res["pose_config"]["init_score"] == "auto"
