"""Every kind of folder the project trains or runs in holds its ``config.yaml`` from the start: the
runs of ``nvsm train`` / ``nvsm.fit`` (nemo, nvsm, anchors), the classifier runs of ``nvsm bench``
(spec, gene) and the folders of ``nvsm bench``, ``nvsm demo``, ``nvsm demo --real`` and ``nvsm
kitti-protocol``. Each test stops the work at its first training unit (or its first piece of work)
and looks at what the folder holds then."""

import pytest
import yaml

from common import tiny_train_config, tiny_train_kwargs


class Stopped(Exception):
    """Raised where a test stops a run, once it has looked at the folder."""


def stop_when(monkeypatch, target, name, folder, seen):
    """Replace ``target.name`` with a function that records ``folder/config.yaml``'s settings in
    ``seen`` and raises :class:`Stopped`."""

    def stop(*args, **kwargs):
        path = folder() if callable(folder) else folder
        seen.append(yaml.safe_load((path / "config.yaml").read_text()) if (path / "config.yaml").exists() else None)
        raise Stopped

    monkeypatch.setattr(target, name, stop)


@pytest.mark.parametrize("method", ["nemo", "nvsm", "anchors"])
def test_a_trained_run_holds_its_run_file_before_its_first_unit(method, tiny_data, tmp_path, monkeypatch):
    import nvsm.nvsm.anchors_model as anchors_model
    import nvsm.nvsm.em as em
    import nvsm.train as train
    from nvsm.api import train_run
    from nvsm.config import RunConfig

    out = tmp_path / method
    seen = []
    if method == "nemo":
        stop_when(monkeypatch, train.EpochStage, "run_unit", out, seen)
    elif method == "nvsm":
        stop_when(monkeypatch, em, "start_training", out, seen)
    else:
        stop_when(monkeypatch, anchors_model, "extract", out, seen)  # its first work: the anchors' features
    cfg = RunConfig(method, tiny_train_config(tiny_data, method=method, shots=3, epochs=2))
    if method == "nvsm":
        from nvsm.nvsm import NVSMConfig

        cfg.options = NVSMConfig(rounds=1, steps_per_round=1)
    with pytest.raises(Stopped):
        train_run(cfg, out, progress=False)
    assert seen == [cfg.to_dict()]  # the run file `nvsm train --config` reruns


def test_a_classifier_run_holds_its_settings_before_its_first_step(tiny_data, tmp_path, monkeypatch):
    import nvsm.baselines.classification as cls_mod
    from nvsm.configs.classifier import ClassifierConfig
    from nvsm.data.format import Dataset
    from nvsm.settings import defaults_of

    split = Dataset(tiny_data).split("car", "train")
    seen = []
    stop_when(monkeypatch, cls_mod.ClassifierSteps, "run_unit", tmp_path / "run", seen)
    cfg = ClassifierConfig(steps=2, batch_size=3, pretrained=False, bin_deg=30.0)
    with pytest.raises(Stopped):
        cls_mod.train_classifier(cfg, [(split, r) for r in split.records[:4]], tmp_path / "run", progress=False)
    assert seen[0]["categories"] == ["car"] and seen[0]["n_images"] == 4
    given = {"steps": 2, "batch_size": 3, "pretrained": False, "bin_deg": 30.0}
    assert seen[0]["classifier"] == {**defaults_of(ClassifierConfig), **given}


def test_the_bench_and_its_classifier_runs_hold_their_settings_from_the_start(tiny_data, tmp_path, monkeypatch):
    import nvsm.baselines.classification as cls_mod
    from nvsm.bench import BenchConfig, run_bench

    out = tmp_path / "bench"
    prof = dict(
        name="tiny",
        data=str(tiny_data),
        out=str(out),
        methods=["spec"],
        categories=["car"],
        shots=[3],
        seeds=[0],
        train=tiny_train_kwargs(),
        classifier={"steps": 2, "batch_size": 4, "pretrained": False},
    )
    (tmp_path / "tiny.yaml").write_text(yaml.safe_dump(prof))
    seen = []
    stop_when(monkeypatch, cls_mod.ClassifierSteps, "run_unit", lambda: out, seen)
    run_bench(BenchConfig.load(str(tmp_path / "tiny.yaml")), progress=False)  # the failed run is recorded
    assert seen[0]["experiment"] == "bench/tiny" and list(seen[0]["runs"]) == ["spec/car/shots3_seed0"]
    stage1 = out / "runs" / "spec" / "car" / "shots3_seed0" / "stage1"
    assert yaml.safe_load((stage1 / "config.yaml").read_text())["classifier"]["steps"] == 2


def test_the_demos_and_the_protocol_write_their_configuration_first(tiny_data, tmp_path, monkeypatch):
    import nvsm.demo_real as demo_real
    import nvsm.kitti_protocol as kitti_protocol
    from nvsm.demo import run_demo
    from nvsm.experiments import Run

    seen = []
    stop_when(monkeypatch, Run, "fit", tmp_path / "demo", seen)  # the demo's first run
    with pytest.raises(Stopped):
        run_demo(tmp_path / "demo", data=tiny_data, quick=True, progress=False)
    stop_when(monkeypatch, demo_real, "ensure_rendered", tmp_path / "real", seen)  # its first piece of work
    with pytest.raises(Stopped):
        demo_real.run_demo_real(tmp_path / "real", data=tiny_data, real_pool=tmp_path / "photos", quick=True)
    stop_when(monkeypatch, kitti_protocol, "ensure_protocol_data", tmp_path / "kitti", seen)
    with pytest.raises(Stopped):
        kitti_protocol.run_protocol(tmp_path / "kitti-data", tmp_path / "kitti", profile="quick", progress=False)
    assert [d["experiment"] for d in seen] == ["demo/quick", "demo-real/quick", "kitti-protocol/quick"]
    assert list(seen[0]["runs"]) == ["nemo", "nvsm"] and seen[1]["real_pool"] == str(tmp_path / "photos")


def test_the_two_quick_demos_build_their_data_in_folders_of_their_own(tmp_path, monkeypatch):
    """`nvsm demo --quick` and `nvsm demo --real --quick` build different small sets, so each has its
    own default folder; both default profiles use the whole rendered benchmark, data/synth."""
    import nvsm.demo as demo
    import nvsm.demo_real as demo_real
    from nvsm.experiments import get_experiment

    quick, real_quick = get_experiment("demo/quick"), get_experiment("demo-real/quick")
    assert (quick.data_train, quick.data_test) != (real_quick.data_train, real_quick.data_test)
    monkeypatch.chdir(tmp_path)
    seen = []
    stop_when(monkeypatch, demo, "_ensure_data", tmp_path / "demo", seen)
    with pytest.raises(Stopped):
        demo.run_demo(tmp_path / "demo", quick=True, progress=False)
    stop_when(monkeypatch, demo_real, "ensure_rendered", tmp_path / "real", seen)
    with pytest.raises(Stopped):
        demo_real.run_demo_real(tmp_path / "real", real_pool=tmp_path / "photos", quick=True)
    assert [d["data"] for d in seen] == ["data/synth-quick", "data/synth-real-quick"]
    assert demo.demo_data("default") == demo_real.demo_data("default", real=True) == "data/synth"
