"""The experiment registry (nvsm.experiments): bench profiles, the demo and the real demo as typed
configurations that resolve into runs of the method registry, checked when they are made."""

import dataclasses

import pytest
import yaml

from nvsm.data.format import Dataset
from nvsm.data.synth import SynthConfig, build_synth
from nvsm.experiments import (
    BenchConfig,
    DemoProfile,
    ProtocolProfile,
    RealDemoProfile,
    get_experiment,
    list_experiments,
    register_experiment,
    write_experiment_config,
)
from nvsm.methods import get_method
from nvsm.nvsm import NVSMConfig
from nvsm.train import TrainConfig


def test_every_experiment_is_listed_and_loads():
    keys = list_experiments()
    assert {"bench/small", "bench/default", "bench/paper-kitti", "bench/paper-pascal3d"} <= set(keys)
    assert {"demo/quick", "demo/default", "demo-real/quick", "demo-real/default"} <= set(keys)
    assert list_experiments("demo") == ["demo/default", "demo/quick"]
    assert list_experiments("kitti-protocol") == [
        "kitti-protocol/default",
        "kitti-protocol/short",
        "kitti-protocol/quick",
    ]
    kinds = {"bench": BenchConfig, "demo": DemoProfile, "demo-real": RealDemoProfile, "kitti-protocol": ProtocolProfile}
    for key in keys:
        exp = get_experiment(key)
        assert isinstance(exp, kinds[exp.kind]) and key == f"{exp.kind}/{exp.name}"
    with pytest.raises(ValueError, match="unknown experiment 'demo/nope'"):
        get_experiment("demo/nope")
    with pytest.raises(ValueError, match="already registered"):
        register_experiment("demo/quick", lambda: None)
    # a copy: changing what get_experiment gave does not change the registry
    get_experiment("demo/quick").train_kwargs["dim"] = 1
    assert get_experiment("demo/quick").train_kwargs == {}


def test_one_default_per_setting():
    """Settings a profile does not name come from the configuration classes: tau from NVSMConfig,
    the backbone and device from TrainConfig; no shipped bench profile repeats tau."""
    tau = next(f.default for f in dataclasses.fields(NVSMConfig) if f.name == "tau")
    small = get_experiment("bench/small")
    assert small.tau == tau and small.backbone == TrainConfig.backbone and small.device == TrainConfig.device
    from nvsm.experiments.bench import PROFILE_DIR

    for path in PROFILE_DIR.glob("*.yaml"):
        assert "tau" not in yaml.safe_load(path.read_text()), path


def test_profiles_are_checked_when_made():
    quick = dict(data_train=8, data_test=2, nemo_steps=1, nvsm_rounds=1, nvsm_steps_per_round=1)
    with pytest.raises(ValueError, match=r"train_kwargs: unknown settings \['dimm'\]"):
        DemoProfile("x", **quick, eval_levels=None, matching_anchors=2, train_kwargs={"dimm": 3})
    with pytest.raises(ValueError, match="nvsm_kwargs: .*tau"):
        DemoProfile("x", **quick, eval_levels=None, matching_anchors=2, nvsm_kwargs={"tau": -1.0})
    with pytest.raises(ValueError, match="train_kwargs: unknown settings \\['epochs'\\]"):  # the demo sets it
        DemoProfile("x", **quick, eval_levels=None, matching_anchors=2, train_kwargs={"epochs": 3})
    real = dict(nvsm_shots=2, real_rounds=1, real_steps_per_round=1, **quick)
    with pytest.raises(ValueError, match="pose_kwargs"):
        RealDemoProfile("x", **real, pose_kwargs={"azimuthz": 3})
    with pytest.raises(ValueError, match="photo_convert: unknown convert_photos options"):
        RealDemoProfile("x", **real, photo_convert={"stretch": 2})
    with pytest.raises(ValueError, match="real_synth"):
        RealDemoProfile("x", **real, real_synth={"n_trains": 2})


def test_demo_runs_are_typed_runs_of_registered_methods(tmp_path):
    runs = get_experiment("demo/quick").runs(tmp_path / "d", "car", 7, 1)
    assert list(runs) == ["nemo", "nvsm"]
    nemo, nvsm = runs["nemo"], runs["nvsm"]
    assert nemo.method == "nemo" and nemo.configs["final_passes"] is None  # the labels alone: no protocol
    assert nemo.configs["train"] == TrainConfig(
        data=str(tmp_path / "d"), category="car", method="nemo", shots=7, seed=1, split_seed=1, epochs=40
    )
    assert nvsm.configs["nvsm"] == NVSMConfig(rounds=2, steps_per_round=25)
    assert nvsm.task.shots == 7 and nvsm.task.categories == ("car",) and nvsm.task.unlabelled is None
    for run in runs.values():
        assert set(run.configs) >= set(get_method(run.method).config_classes)
    out = write_experiment_config(tmp_path / "o", get_experiment("demo/quick"), {"nemo": nemo.to_dict()}, seed=1)
    doc = yaml.safe_load(out.read_text())
    assert doc["experiment"] == "demo/quick" and doc["seed"] == 1 and doc["profile"]["nemo_steps"] == 40
    assert doc["runs"]["nemo"]["train"]["epochs"] == 40 and doc["runs"]["nemo"]["train"]["lr"] == TrainConfig.lr


def test_real_demo_runs(tmp_path):
    data = tmp_path / "synth"
    build_synth(
        data, SynthConfig(categories=("car",), n_train=6, n_test=2, scale=0.25, seed=3, procedural=True), progress=False
    )
    prof = get_experiment("demo-real/quick")
    runs = prof.runs(data, "car", 0)
    assert list(runs) == ["anchors", "nemo", "nvsm-rendered"]  # no pool, no KITTI cars
    n = len(Dataset(data).split("car", "train").records)
    assert runs["nemo"].configs["train"].epochs == max(1, -(-4 * 8 // n))  # ceil(4 steps * batch 8 / images)
    runs = prof.runs(data, "car", 0, pool=tmp_path / "photos", kitti7_data=tmp_path / "k7")
    assert list(runs) == ["anchors", "nemo", "nvsm", "nvsm-kitti7", "nvsm-rendered"]  # MODELS' order
    assert runs["nvsm"].task.unlabelled == str(tmp_path / "photos") and runs["nvsm"].configs["train"].shots is None
    k7 = runs["nvsm-kitti7"]
    assert k7.task.unlabelled == str(tmp_path / "k7") and k7.configs["train"].data == str(tmp_path / "k7")
    assert k7.configs["nvsm"].warmup_steps == 300 and k7.configs["nvsm"].initial_features == "model"
    assert all(r.configs["train"].freeze_stages == -1 for r in runs.values())


def test_the_cli_knows_every_protocol_profile():
    """``nvsm kitti-protocol --profile`` takes its choices from a torch-free list of the names."""
    from nvsm.configs.kitti_protocol import PROFILE_NAMES
    from nvsm.experiments.kitti import PROFILES

    assert tuple(sorted(PROFILES)) == PROFILE_NAMES


def test_protocol_profiles_are_made_from_their_torch_free_settings():
    """The protocol's profiles are written once, as data (nvsm.configs.kitti_protocol): the registry
    makes each from its settings over ProtocolProfile's defaults, and `--profile` offers those names."""
    from nvsm.cli import build_parser
    from nvsm.configs.kitti_protocol import PROFILE_SETTINGS

    assert list_experiments("kitti-protocol") == [f"kitti-protocol/{n}" for n in PROFILE_SETTINGS]
    for name, settings in PROFILE_SETTINGS.items():
        prof = get_experiment(f"kitti-protocol/{name}")
        assert {k: getattr(prof, k) for k in settings} == settings and prof == ProtocolProfile(name, **settings)
    ap = build_parser()
    for name in PROFILE_SETTINGS:  # --profile takes each name (ProtocolSettings.profile's choices), no other
        assert ap.parse_args(["kitti-protocol", "--data", "d", "--profile", name]).profile == name
    with pytest.raises(SystemExit):
        ap.parse_args(["kitti-protocol", "--data", "d", "--profile", "paper"])
