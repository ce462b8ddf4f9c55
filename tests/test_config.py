"""Typed configurations: validation naming the field, nested run files (nvsm.config.RunConfig), the
recommended preset, and `nvsm train` built from the config classes (--config, --preset, flags)."""

import dataclasses
import json

import pytest
import yaml

from common import run_sections
from nvsm.baselines.classification import ClassifierConfig
from nvsm.cli import build_parser, main, train_config_from_args
from nvsm.config import RunConfig, preset_path
from nvsm.nvsm import NVSMConfig
from nvsm.pose import PoseConfig
from nvsm.settings import add_override_arguments, read_yaml
from nvsm.train import TrainConfig, train

BENCH_DEFAULT = preset_path("recommended").parents[1] / "bench" / "default.yaml"


@pytest.mark.parametrize(
    "cls, kw, msg",
    [
        (TrainConfig, dict(lr="fast"), r"TrainConfig\.lr: expected a number, got 'fast'"),
        (TrainConfig, dict(momentum=1.5), r"TrainConfig\.momentum: must be <= 1"),
        (TrainConfig, dict(flip="yes"), r"TrainConfig\.flip: expected true or false"),
        (TrainConfig, dict(temperature=0.0), r"TrainConfig\.temperature: must be > 0"),
        (TrainConfig, dict(num_workers="2"), r"TrainConfig\.num_workers: expected a whole number"),
        (NVSMConfig, dict(tau="high"), r"NVSMConfig\.tau: expected a number"),
        (NVSMConfig, dict(region="all"), r"NVSMConfig\.region: must be one of \['object', 'full'\]"),
        (NVSMConfig, dict(imagenet_strides=[4]), r"NVSMConfig\.imagenet_strides\[0\]: must be one of \[8, 16, 32\]"),
        (ClassifierConfig, dict(steps=0), r"ClassifierConfig\.steps: must be >= 1"),
        (PoseConfig, dict(steps=-1), r"PoseConfig\.steps: must be >= 0"),
        (PoseConfig, dict(init_score="best"), r"PoseConfig\.init_score: must be one of \['auto', 'loss', 'object'\]"),
        (PoseConfig, dict(threads=0), r"PoseConfig\.threads: must be >= 1"),
        (PoseConfig, dict(flip_test=1), r"PoseConfig\.flip_test: expected true or false"),
    ],
)
def test_wrong_types_and_ranges_name_the_field(cls, kw, msg):
    base = dict(data="d", category="car") if cls is TrainConfig else {}
    with pytest.raises(ValueError, match=msg):
        cls(**base, **kw)


def test_run_file_round_trip_and_refusals(tmp_path):
    cfg = RunConfig.from_dict(
        {
            "method": "nvsm",
            "data": {"data": "d", "category": "car", "shots": 7},
            "optimisation": {"lr": 1e-3},
            "nvsm": {"warmup_steps": 5, "imagenet_strides": [16, 32]},
        }
    )
    assert cfg.train.lr == 1e-3 and cfg.train.method == "nvsm" and cfg.options.imagenet_strides == (16, 32)
    again = RunConfig.from_dict(yaml.safe_load(cfg.to_yaml()))
    assert again == cfg
    d = cfg.to_dict()  # every setting, nested
    assert {f.name for f in dataclasses.fields(TrainConfig)} - {"method"} == {
        k for sec in ("data", "model", "loss", "optimisation") for k in d[sec]
    }
    for bad, msg in [
        (
            {"data": {"data": "d", "category": "c"}, "optimisation": {"learning_rate": 1}},
            r"optimisation: unknown settings \['learning_rate'\]",
        ),
        (
            {"data": {"data": "d", "category": "c"}, "nvsm": {"tau": 0.8}},
            r"unknown sections \['nvsm'\] for method 'nemo'",
        ),
        ({"method": "bogus", "data": {"data": "d", "category": "c"}}, "unknown method 'bogus'"),
        ({"data": {"category": "c"}}, "'data' is required"),
        (
            {"data": {"data": "d", "category": "c"}, "optimisation": {"epochs": "many"}},
            r"TrainConfig\.epochs: expected a whole number",
        ),
    ]:
        with pytest.raises(ValueError, match=msg):
            RunConfig.from_dict(bad, "run.yaml")


def test_recommended_preset_is_the_benchmark_default_profiles_nvsm_settings():
    preset = read_yaml(preset_path("recommended"))
    assert preset["method"] == "nvsm"
    assert preset["nvsm"] == yaml.safe_load(BENCH_DEFAULT.read_text())["nvsm"]
    with pytest.raises(ValueError, match="neither a file nor a shipped preset"):
        preset_path("fastest")


def test_cli_defaults_and_help_come_from_the_config_classes(capsys):
    ap = build_parser()
    with pytest.raises(SystemExit):
        ap.parse_args(["train", "--help"])
    help_text = capsys.readouterr().out
    for cls in (TrainConfig, NVSMConfig):
        for f in dataclasses.fields(cls):
            if f.metadata.get("section") and f.metadata.get("cli", True):
                flag = f.metadata.get("flag") or "--" + f.name.replace("_", "-")
                assert flag in help_text, flag
    assert f"(default: {TrainConfig.__dataclass_fields__['lr'].default})" in help_text
    with pytest.raises(SystemExit):  # a range of the class, refused by the parser
        ap.parse_args(["train", "--out", "o", "--momentum", "2"])


def test_run_file_errors_name_the_file_and_the_setting(tmp_path):
    f = tmp_path / "run.yaml"
    for body, msg in [
        ({"optimisation": {"lr": "fast"}}, r"run\.yaml: TrainConfig\.lr: expected a number, got 'fast'"),
        ({"method": "nvsm", "nvsm": {"tau": "high"}}, r"run\.yaml: NVSMConfig\.tau: expected a number"),
        ({"method": "nvsm", "nvsm": {"taux": 1}}, r"run\.yaml: nvsm: unknown settings \['taux'\] \(known: \["),
        ({"method": "nvsm", "nvsm": [1]}, r"run\.yaml: nvsm: expected a mapping of settings"),
    ]:
        f.write_text(yaml.safe_dump({"data": {"data": "d", "category": "car"}, **body}))
        with pytest.raises(ValueError, match=msg):
            RunConfig.load(f)


def test_method_flag_over_a_file_of_another_method(tmp_path, caplog):
    """`--method nemo` over an NVSM run file (a run folder's config.yaml, the recommended preset)
    trains NeMo with the file's shared settings, leaving out (and saying so) the NVSM section."""
    f = tmp_path / "config.yaml"
    f.write_text(
        yaml.safe_dump(
            {
                "method": "nvsm",
                "data": {"data": "d", "category": "car"},
                "optimisation": {"lr": 0.002},
                "nvsm": {"tau": 0.7},
                "pool": {"unlabelled": "p"},
            }
        )
    )
    ap = build_parser()
    cfg = train_config_from_args(ap.parse_args(["train", "--config", str(f), "--method", "nemo", "--out", "o"]))
    assert cfg.method == "nemo" and cfg.train.method == "nemo" and cfg.options is None and cfg.train.lr == 0.002
    assert cfg.pool["unlabelled"] is None
    assert "leaving out the 'nvsm', 'pool' section(s)" in caplog.text
    cfg = train_config_from_args(
        ap.parse_args(
            ["train", "--preset", "recommended", "--method", "nemo", "--out", "o", "--data", "d", "--category", "car"]
        )
    )
    assert cfg.method == "nemo" and cfg.options is None
    cfg = train_config_from_args(ap.parse_args(["train", "--config", str(f), "--out", "o"]))  # the file's method
    assert cfg.method == "nvsm" and cfg.options.tau == 0.7 and cfg.pool["unlabelled"] == "p"


TINY = run_sections(epochs=1)


def test_train_from_a_run_file_with_flags_over_it(tiny_data, tmp_path):
    f = tmp_path / "run.yaml"
    f.write_text(
        yaml.safe_dump(
            {
                "method": "nvsm",
                "data": {"data": str(tiny_data), "category": "car", "shots": 3},
                **TINY,
                "nvsm": {"rounds": 1, "steps_per_round": 1, "elevation_offsets_deg": [0.0], "refine_steps": 0},
            }
        )
    )
    out = tmp_path / "run"
    assert main(["train", "--config", str(f), "--out", str(out), "--lr", "0.001", "--no-progress"]) == 0
    assert (out / "em_log.jsonl").exists()  # the file's method trained
    saved = read_yaml(out / "config.yaml")
    assert (
        saved["optimisation"]["lr"] == 0.001
        and saved["optimisation"]["batch_size"] == 4
        and saved["nvsm"]["rounds"] == 1
    )
    assert json.loads((out / "config.json").read_text())["train"]["lr"] == 0.001
    assert RunConfig.load(out / "config.yaml").to_dict() == saved  # the saved file is a run file
    # an NVSM option without --method nvsm is refused, not ignored
    assert (
        main(["train", "--data", str(tiny_data), "--category", "car", "--out", str(tmp_path / "x"), "--tau", "0.5"])
        == 2
    )


def test_the_method_named_is_the_one_that_trains(tiny_data, tmp_path):
    with pytest.raises(ValueError, match="train\\(\\) trains NeMo, but TrainConfig.method is 'nvsm'"):
        train(TrainConfig(data=str(tiny_data), category="car", method="nvsm"), tmp_path / "r", progress=False)
    assert not (tmp_path / "r").exists()


def test_config_classes_live_in_torch_free_modules_and_keep_their_old_names():
    """The classes are nvsm.configs' (torch-free, so nvsm --help needs no torch); the modules that use
    them keep exporting the same objects."""
    import nvsm.app
    import nvsm.configs as C
    import nvsm.detect
    import nvsm.kitti_protocol

    assert TrainConfig is C.TrainConfig and NVSMConfig is C.NVSMConfig and PoseConfig is C.PoseConfig
    assert ClassifierConfig is C.ClassifierConfig and nvsm.detect.DetectConfig is C.DetectConfig
    assert nvsm.app.ServeConfig is C.ServeConfig
    assert (
        nvsm.kitti_protocol.METHODS is C.kitti_protocol.METHODS and nvsm.kitti_protocol.SHOTS is C.kitti_protocol.SHOTS
    )
    assert PoseConfig.nemo().steps == 300 and PoseConfig().initial_poses().shape == (144, 4)


def test_override_arguments_refuse_what_they_cannot_generate():
    import argparse

    with pytest.raises(ValueError, match="PoseConfig has no setting 'stepz'"):
        add_override_arguments(argparse.ArgumentParser(), PoseConfig, ("stepz",))
    with pytest.raises(ValueError, match="PoseConfig.use_clutter: a switch that overrides must default to off"):
        add_override_arguments(argparse.ArgumentParser(), PoseConfig, ("use_clutter",))


def test_options_outside_the_config_classes_take_their_defaults_from_them():
    """One default per setting: nvsm.evaluate's PoseConfig options, `nvsm analyse matching --region`
    and nvsm.analysis.matching_quality's region default to the configuration classes' own."""
    import inspect

    import nvsm
    from nvsm.analysis import matching_quality

    params = inspect.signature(nvsm.evaluate).parameters
    pose = PoseConfig()
    pairs = {"backend": "backend", "flip_test": "flip_test", "front_back": "frontback"}
    pairs["front_back_diagonal"] = "frontback_diagonal"
    assert {p: params[p].default for p in pairs} == {p: getattr(pose, f) for p, f in pairs.items()}
    region = build_parser().parse_args(["analyse", "matching", "--data", "d"]).region
    assert region == inspect.signature(matching_quality).parameters["region"].default == NVSMConfig().region


def test_synth_config_is_a_typed_setting_in_a_torch_free_module():
    """SynthConfig lives in nvsm.configs.synth (nvsm.data.synth keeps the name) and is checked when
    built, naming the field."""
    import nvsm.configs as C
    import nvsm.data.synth

    assert nvsm.data.synth.SynthConfig is C.SynthConfig and nvsm.data.synth.SYNTH_CROPS is C.synth.SYNTH_CROPS
    assert C.SynthConfig(categories=["car"]).categories == ("car",)  # lists become tuples
    for kw, msg in ((dict(n_train=-1), "SynthConfig.n_train: must be >= 0"), (dict(scale="big"), "SynthConfig.scale")):
        with pytest.raises(ValueError, match=msg):
            C.SynthConfig(**kw)
