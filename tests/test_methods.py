"""The method registry (nvsm.methods): a fifth method is one class and a registration, and the bench
runs it, records it and tables it; a backbone registered with register_backbone serves Spec/Gene."""

import json
import math

import pytest
import torch
import yaml

import nvsm.backbones as bb
import nvsm.methods.base as mb
from nvsm.backbones import FeatureExtractor, register_backbone
from nvsm.baselines.classification import ClassifierConfig, PoseClassifier
from nvsm.bench import BenchConfig, plan_jobs, run_bench
from nvsm.data.format import Dataset
from nvsm.geometry import pose_error
from nvsm.methods import Evaluation, Method, get_method, list_methods, register_method
from nvsm.methods.classifiers import metrics_by_level


def test_builtin_methods_in_table_order():
    assert list_methods()[:4] == ["spec", "gene", "nemo", "nvsm"]
    assert get_method("gene").pools_categories and not get_method("spec").pools_categories
    with pytest.raises(ValueError, match="unknown method 'nope'"):
        get_method("nope")
    with pytest.raises(ValueError, match="already registered"):
        register_method("nvsm")(Method)


FRONT = (0.0, 0.0, 0.0, 5.0)


class FrontPredictor:
    """Predicts the pose ``FRONT`` for every image."""

    def evaluate(self, split, device="cpu", progress=False):
        pred = torch.tensor([FRONT] * len(split.records), dtype=torch.float64)
        err = pose_error(pred, torch.tensor([r.pose for r in split.records], dtype=torch.float64))
        return Evaluation(metrics_by_level(split.records, err), 0.0)


@pytest.fixture
def fifth_method(monkeypatch):
    monkeypatch.setattr(mb, "_REGISTRY", dict(mb._REGISTRY))

    @register_method("front")
    class Front(Method):
        title = "Always front"
        sections = ("data",)

        def configs(self, profile, category, shots, seed):
            return {}

        def fit(self, task, configs, run, progress=True):
            (run / "fitted.json").write_text(json.dumps({"categories": list(task.categories), "shots": task.shots}))
            return {c: None for c in task.categories}

        def load(self, run, configs):
            return FrontPredictor()

    return Front


def test_a_fifth_method_runs_in_the_bench(fifth_method, tiny_data, tmp_path):
    prof = tmp_path / "p.yaml"
    prof.write_text(
        yaml.safe_dump(
            {
                "name": "p",
                "data": str(tiny_data),
                "out": str(tmp_path / "out"),
                "methods": ["front"],
                "categories": ["car"],
                "shots": [3],
                "seeds": [0],
            }
        )
    )
    cfg = BenchConfig.load(str(prof))
    assert [j.key for j in plan_jobs(cfg)] == ["front/car/shots3_seed0"]
    res = json.loads(run_bench(cfg, progress=False).read_text())
    run = res["runs"]["front/car/shots3_seed0"]
    assert run["status"] == "ok", run.get("error")
    assert json.loads((tmp_path / "out/runs/front/car/shots3_seed0/fitted.json").read_text()) == {
        "categories": ["car"],
        "shots": 3,
    }
    # the known answer: the share of each level's test images within pi/6 of the front pose
    split = Dataset(tiny_data).split("car", "test")
    for rec in run["records"]:
        recs = [r for r in split.records if r.occlusion_level == rec["occlusion_level"]]
        err = pose_error(
            torch.tensor([FRONT] * len(recs), dtype=torch.float64),
            torch.tensor([r.pose for r in recs], dtype=torch.float64),
        )
        assert rec["n"] == len(recs) and rec["acc_pi_6"] == pytest.approx(float((err < math.pi / 6).double().mean()))
    assert "| Always front |" in (tmp_path / "out" / "tables.md").read_text()


def test_a_registered_backbone_serves_the_classifiers(monkeypatch):
    monkeypatch.setattr(bb, "_REGISTRY", dict(bb._REGISTRY))

    @register_backbone("tiny-cls")
    def _tiny(dim: int, pretrained: bool) -> FeatureExtractor:
        body = torch.nn.Conv2d(3, 6, kernel_size=8, stride=8)
        return FeatureExtractor(body, 6, dim, "tiny-cls", pretrained, (0.5,) * 3, (0.5,) * 3)

    model = PoseClassifier(ClassifierConfig(backbone="tiny-cls", pretrained=False), ["car"])
    assert model.trunk.dim == 6
    logits = model(torch.rand(2, 3, 32, 48))
    assert [x.shape for x in logits] == [(2, 24), (2, 12), (2, 12)]
    with pytest.raises(ValueError, match="unknown backbone 'nope'"):
        PoseClassifier(ClassifierConfig(backbone="nope", pretrained=False), ["car"])


def test_a_registered_method_that_takes_a_pool_gets_nvsm_trains_unlabelled(monkeypatch):
    """``nvsm train --unlabelled`` follows the registry (:attr:`Method.takes_pool`), not a method's name."""
    from nvsm.cli import build_parser
    from nvsm.cli.training import train_config_from_args

    monkeypatch.setattr(mb, "_REGISTRY", dict(mb._REGISTRY))

    @register_method("selfpool")
    class SelfPool(Method):
        takes_pool = True

        def run_configs(self, config):
            return {"train": config.train}

    argv = ["train", "--data", "d", "--category", "car", "--out", "o", "--unlabelled", "photos"]
    cfg = train_config_from_args(build_parser().parse_args([*argv, "--method", "selfpool"]))
    assert cfg.method == "selfpool" and cfg.pool["unlabelled"] == "photos"
    assert mb.pool_methods() == ["nvsm", "selfpool"]
    with pytest.raises(ValueError, match=r"method nemo takes no unlabelled pool .*\['nvsm', 'selfpool'\]"):
        train_config_from_args(build_parser().parse_args([*argv, "--method", "nemo"]))
