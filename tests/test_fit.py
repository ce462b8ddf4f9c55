"""nvsm.fit: train from a RunConfig / dict / YAML run file through the methods registry, return the
loaded run; the same code path (and the same run folder) as ``nvsm train``."""

from __future__ import annotations

import math

import pytest
import torch
import yaml
from PIL import Image

import nvsm
from common import run_sections
from nvsm.api import LoadedRun, PosePrediction, train_run
from nvsm.cli import main
from nvsm.config import RunConfig
from nvsm.data.format import Dataset

TINY = run_sections(epochs=1)


def run_file(tiny_data, method: str = "nemo", **sections) -> dict:
    return {"method": method, "data": {"data": str(tiny_data), "category": "car", "shots": 3}, **TINY, **sections}


def test_fit_returns_the_loaded_run_and_writes_what_nvsm_train_writes(tiny_data, tmp_path):
    cfg = run_file(tiny_data)
    run = nvsm.fit(cfg, out=tmp_path / "api", progress=False)
    assert isinstance(run, LoadedRun) and run.method == "nemo" and run.category == "car"
    split = Dataset(tiny_data).split("car", "test")
    rec = split.records[0]
    run.pose_config.steps = 2
    pose = run.predict(Image.open(split.image_path(rec)), box=tuple(rec.bbox))
    assert isinstance(pose, PosePrediction) and math.isfinite(pose.azimuth)

    f = tmp_path / "run.yaml"
    f.write_text(yaml.safe_dump(cfg))
    assert main(["train", "--config", str(f), "--out", str(tmp_path / "cli"), "--no-progress"]) == 0
    api, cli = tmp_path / "api", tmp_path / "cli"
    assert (api / "config.yaml").read_bytes() == (cli / "config.yaml").read_bytes()
    assert (api / "config.json").read_bytes() == (cli / "config.json").read_bytes()
    assert sorted(p.name for p in api.iterdir()) == sorted(p.name for p in cli.iterdir())
    a, b = torch.load(api / "model.pt", weights_only=False), torch.load(cli / "model.pt", weights_only=False)
    assert a["state"].keys() == b["state"].keys()
    assert all(torch.equal(a["state"][k], b["state"][k]) for k in a["state"])  # same seeds: the same weights

    # a RunConfig object and a YAML path are accepted too; the saved config.yaml is a run file
    again = nvsm.fit(RunConfig.load(f), out=tmp_path / "obj", progress=False)
    assert (tmp_path / "obj" / "config.yaml").read_bytes() == (api / "config.yaml").read_bytes()
    assert torch.equal(again.model.memory.features, run.model.memory.features)
    assert train_run(api / "config.yaml", tmp_path / "path", progress=False) == tmp_path / "path"
    assert (tmp_path / "path" / "config.yaml").read_bytes() == (api / "config.yaml").read_bytes()


def test_fit_trains_the_method_the_config_names(tiny_data, tmp_path):
    nv = run_file(
        tiny_data, "nvsm", nvsm={"rounds": 1, "steps_per_round": 1, "elevation_offsets_deg": [0.0], "refine_steps": 0}
    )
    run = nvsm.fit(nv, out=tmp_path / "nvsm", progress=False)
    assert isinstance(run, LoadedRun) and run.method == "nvsm" and (tmp_path / "nvsm" / "em_log.jsonl").exists()
    anchors = nvsm.fit(run_file(tiny_data, "anchors"), out=tmp_path / "anchors", progress=False)
    assert isinstance(anchors, LoadedRun) and anchors.method == "anchors"


def test_fit_refusals(tiny_data, tmp_path):
    with pytest.raises(ValueError, match="not trained with `nvsm train`"):  # the baselines run in nvsm bench
        nvsm.fit(run_file(tiny_data, "spec"), out=tmp_path / "spec", progress=False)
    with pytest.raises(ValueError, match=r"config: optimisation: unknown settings \['speed'\]"):
        nvsm.fit({**run_file(tiny_data), "optimisation": {"speed": 1}}, out=tmp_path / "x", progress=False)
    with pytest.raises(TypeError, match="config: a RunConfig"):
        nvsm.fit(3, out=tmp_path / "y")
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()
