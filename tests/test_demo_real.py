"""``nvsm demo --real`` on a tiny procedural dataset with tiny random models (the pipeline, not the numbers).

With ``NVSM_SHARED`` naming a folder without the real data the real pieces are skipped and the report
says so; with neither ``--real-pool`` nor ``NVSM_SHARED`` the demo stops before any work; with the
shared data (``$NVSM_SHARED``) a few real photos and the KITTI cars are converted and every model is
measured on them."""

import json
import os
import shutil
from pathlib import Path

import pytest

from common import tiny_train_kwargs
from nvsm.demo_real import RealDemoProfile, run_demo_real, shared_root

TINY = dict(
    nemo_steps=2,
    nvsm_shots=3,
    nvsm_rounds=1,
    nvsm_steps_per_round=2,
    real_rounds=1,
    real_steps_per_round=2,
    real_warmup_steps=1,
    eval_levels=(0,),
    photo_limit=12,
    pool_limit=8,
    train_kwargs=tiny_train_kwargs(),
    nvsm_kwargs=dict(elevation_offsets_deg=(0.0,), refine_steps=2),
    pose_kwargs=dict(steps=3),  # every evaluation's refinement (default 30 steps)
)


@pytest.fixture(scope="module")
def tiny_data(tiny_data, tmp_path_factory):
    """A copy of the tiny dataset in a folder of its own: the demo writes its datasets beside it."""
    return Path(shutil.copytree(tiny_data, tmp_path_factory.mktemp("dr") / "synth"))


def test_demo_real_without_real_data_stops_before_any_work(tmp_path, monkeypatch):
    monkeypatch.delenv("NVSM_SHARED", raising=False)
    with pytest.raises(ValueError, match="--real-pool DIR .* or set NVSM_SHARED"):
        run_demo_real(tmp_path / "demo", data=tmp_path / "synth", progress=False)
    monkeypatch.setenv("NVSM_SHARED", str(tmp_path / "nowhere"))
    with pytest.raises(ValueError, match="NVSM_SHARED=.*nowhere: no such folder"):
        run_demo_real(tmp_path / "demo", data=tmp_path / "synth", progress=False)
    assert os.listdir(tmp_path) == []  # no run folder, no dataset


def test_demo_real_without_shared_skips_real_pieces(tiny_data, tmp_path, monkeypatch):
    (tmp_path / "empty").mkdir()
    monkeypatch.setenv("NVSM_SHARED", str(tmp_path / "empty"))
    assert shared_root() == tmp_path / "empty"
    monkeypatch.chdir(tmp_path)
    report = run_demo_real(
        tmp_path / "demo",
        data=tiny_data,
        progress=False,
        profile=RealDemoProfile("tiny", 12, 3, **TINY),
    )
    text = report.read_text()
    assert "| ImageNet features + rendered anchors (no training) |" in text and "| NeMo, all rendered labels |" in text
    assert "| NVSM, 3 rendered labels + rendered pool |" in text
    assert "real-pool model was not trained" in text and "not found (skipped)" in text
    assert "KITTI-label model was not trained" in text
    for m in ("anchors", "nemo", "nvsm-rendered"):
        res = json.loads((tmp_path / "demo" / m / "eval_rendered_test.json").read_text())
        assert res["n_images"] == 3 and m in {"anchors": "anchors", "nemo": "nemo", "nvsm-rendered": "nvsm-rendered"}
        assert f"{100 * res['by_occlusion']['L0']['acc_pi_6']:.1f}" in text
    assert not (tmp_path / "demo" / "nvsm").exists() and not (tmp_path / "demo" / "nvsm-kitti7").exists()
    assert sorted(os.listdir(tmp_path)) == ["demo", "empty"]  # its report is in the run folder only (no docs/)
    # a second call reuses every model and evaluation and writes the same table
    again = run_demo_real(
        tmp_path / "demo", data=tiny_data, progress=False, profile=RealDemoProfile("tiny", 12, 3, **TINY)
    )
    assert again.read_text().split("## Settings")[0] == text.split("## Settings")[0]


@pytest.mark.slow
def test_demo_real_with_shared_photos_and_kitti(tiny_data, tmp_path):
    root = shared_root()
    if (
        root is None
        or not (root / "data" / "real_car_photos" / "index.jsonl").exists()
        or not (root / "data" / "kitti_dev" / "label_2").exists()
    ):
        pytest.skip("the shared real photos / KITTI cars (kitti_dev) are not here (set NVSM_SHARED)")
    # the real-photo models on a second rendered set with the car-shaped mesh; renders of unseen models
    extra = dict(
        real_synth=dict(n_train=12, n_test=2, procedural=True, seed=4, occlusion_levels=(0,)),
        real_train_kwargs=dict(mesh="car"),
        unseen_test=3,
        unseen_synth=dict(procedural=True, seed=5, occlusion_levels=(0,)),
        kitti_steps=(1, 1, 2),  # the KITTI-label model's warm-up, rounds, steps per round (default 300, 3, 100)
    )
    prof = RealDemoProfile("tiny", 12, 3, **TINY, **extra)
    report = run_demo_real(tmp_path / "demo", data=tiny_data, progress=False, profile=prof)
    text = report.read_text()
    assert f"Rendered labels of the two models meant for real photos: `{tiny_data.parent / 'synth-cars-tiny'}`" in text
    assert json.loads((tmp_path / "demo" / "nvsm" / "config.json").read_text())["train"]["data"] == str(
        tiny_data.parent / "synth-cars-tiny"
    )
    from nvsm.model import PoseModel

    assert PoseModel.load(tmp_path / "demo" / "nvsm" / "model.pt")[0].config.mesh == "car"
    for m in ("nemo", "nvsm-kitti7"):  # the KITTI-label model's protocol dataset lists no rendered models
        assert PoseModel.load(tmp_path / "demo" / m / "model.pt")[0].config.mesh == "cuboid"
    for m in ("anchors", "nvsm", "nvsm-kitti7"):  # every model on the 3 renders of unseen models
        assert json.loads((tmp_path / "demo" / m / "eval_unseen.json").read_text())["n_images"] == 3
    assert "| NVSM, all rendered labels + real pool (no real label) |" in text and "## Web photos per view" in text
    assert "| NVSM, 7 real KITTI labels + rendered labels + real pool |" in text
    # the sources are named relative to the shared folder, never by this machine's path
    assert "converted from `<shared>/data/real_car_photos`" in text and str(root) not in text
    assert "the cars of `<shared>/data/kitti_dev`" in text
    assert "## The real-pool model's EM rounds" in text and "| 1 | 8 |" in text
    cfg = json.loads((tmp_path / "demo" / "nvsm" / "config.json").read_text())
    assert cfg["pool_size"] == 8 and cfg["n_labelled"] == 12 and cfg["unlabelled"]["labels"] == {"none": 8}
    from nvsm.data.format import Dataset

    n = len(Dataset(tiny_data.parent / "real_car_photos-tiny").split("car", "test").records)
    assert 6 <= n <= 12  # at most 2 a view of the 6 labelled views (front_right has 3, rear_right 1)
    kitti = Dataset(tiny_data.parent / "kitti_dev_cars-tiny")
    n_test, n_train = (len(kitti.split("car", s).records) for s in ("test", "train"))
    assert n_test + n_train == 89  # the cars that nvsm data kitti --min-box-side 40 --max-truncation 0.3 keeps
    for m in ("anchors", "nemo", "nvsm-rendered", "nvsm", "nvsm-kitti7"):
        ph = json.loads((tmp_path / "demo" / m / "eval_photos_test.json").read_text())["coarse_viewpoint"]
        assert ph["n"] == n and f"{100 * ph['accuracy']:.1f} (n={n})" in text
        k = json.loads((tmp_path / "demo" / m / "eval_kitti_test.json").read_text())
        assert k["overall"]["n"] == n_test
        # the model trained on KITTI's training cars is not measured on them
        assert (tmp_path / "demo" / m / "eval_kitti_train.json").exists() == (m != "nvsm-kitti7")
    # the 7 labelled KITTI cars come from the training frames, never from the held-out ones
    labelled = Dataset(tmp_path / "demo" / "data-kitti7").split("car", "train").records
    test_ids = {r.id for r in kitti.split("car", "test").records}
    assert sum(r.id in {x.id for x in kitti.split("car", "train").records} for r in labelled) == 7
    assert not test_ids & {r.id for r in labelled}


def test_run_demo_real_takes_its_defaults_from_demo_settings(tmp_path, monkeypatch):
    """run_demo_real's keyword defaults are nvsm.configs.demo.DemoSettings(real=True)'s, its report's
    command line that of its settings (`nvsm demo --real` for the defaults), and what it builds where
    it finds no data is the benchmark for the `default` profile only (a small car set for the others)."""
    import nvsm.demo_real as demo_real
    from nvsm.configs.demo import DemoSettings
    from nvsm.data.synth import SynthConfig
    from nvsm.experiments import get_experiment, list_experiments

    seen = []
    monkeypatch.setattr(demo_real, "_run_demo_real", lambda s, progress, profile, command: seen.append((s, command)))
    run_demo_real()
    run_demo_real(quick=True, seed=2, real_pool=Path("p"))
    run_demo_real(command="given")
    assert seen == [
        (DemoSettings(real=True), "nvsm demo --real"),
        (DemoSettings(real=True, quick=True, seed=2, real_pool="p"), "nvsm demo --real --quick --real-pool p --seed 2"),
        (DemoSettings(real=True), "given"),
    ]
    built = []
    monkeypatch.setattr(demo_real, "build_synth", lambda path, cfg, progress: built.append(cfg))
    profiles = [get_experiment(k) for k in list_experiments("demo-real")] + [RealDemoProfile("tiny", 12, 3, **TINY)]
    for prof in profiles:
        assert demo_real.ensure_rendered(tmp_path / prof.name, prof, "car", False)
    quick = profiles[1]
    assert [p.name for p in profiles] == ["default", "quick", "tiny"]
    assert built == [
        SynthConfig(),
        SynthConfig(categories=("car",), n_train=quick.data_train, n_test=quick.data_test),
        SynthConfig(categories=("car",), n_train=12, n_test=3),
    ]
