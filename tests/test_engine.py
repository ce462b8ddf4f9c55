"""The training engine (nvsm.engine): the run file and configuration written at the start, the
folder's lock, every generator's state in the checkpoint (a stopped and resumed run equals the
uninterrupted one), the time budget; and the classification baseline trained through it."""

import json
import random
import subprocess
import sys

import numpy as np
import pytest
import torch
import yaml

import nvsm.baselines.classification as cls_mod
from nvsm.baselines.classification import ClassifierConfig, train_classifier
from nvsm.data.format import Dataset
from nvsm.data.synth import SynthConfig, build_synth
from nvsm.engine import Engine, generator_states, restore_generators
from nvsm.io import CheckpointError


class Noisy:
    """A toy stage: each unit one SGD step of a linear model on data drawn from torch's, Python's
    and NumPy's global generators and from a generator of its own (saved in the checkpoint)."""

    def __init__(self, seed=3, check=None):
        self.gen = torch.Generator().manual_seed(seed)
        self.check = check

    def run_unit(self, eng, unit):
        if self.check is not None:
            self.check(eng, unit)
        x = torch.randn(8, 4) + torch.rand(8, 4, generator=self.gen) + random.random() + float(np.random.rand())
        loss = ((eng.model(x) - x.sum(1, keepdim=True)) ** 2).mean()
        eng.optimizer.zero_grad()
        loss.backward()
        eng.optimizer.step()
        return {"loss": float(loss.detach())}

    def state(self):
        return {"toy_rng": self.gen.get_state()}

    def load_state(self, ck):
        self.gen.set_state(ck["toy_rng"])


def toy_run(out, target, stage=None, max_minutes=None, sections=None):
    """Train the toy model in ``out`` to ``target`` units; returns its weights and the log's losses."""
    with Engine.open(out, "toy", unit="step", max_minutes=max_minutes, checkpoint_seconds=0.0) as eng:
        resolved = {"toy": {"lr": 0.05, "target": target}}
        assert eng.begin(resolved, ("toy",), ("target",), target, sections=sections)
        eng.seed(0)
        model = torch.nn.Linear(4, 1)
        eng.setup(model, torch.optim.Adam(model.parameters(), lr=0.05), parallel=False)
        eng.run_units(stage or Noisy(), target)
    rows = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
    return {k: v.clone() for k, v in model.state_dict().items()}, [r["loss"] for r in rows]


def test_a_stopped_and_resumed_run_draws_what_the_uninterrupted_one_draws(tmp_path):
    whole, losses = toy_run(tmp_path / "whole", 6)
    toy_run(tmp_path / "pieces", 2)
    random.random(), np.random.rand(), torch.rand(3)  # the process's generators move on in between
    pieces, losses2 = toy_run(tmp_path / "pieces", 6)
    assert all(torch.equal(whole[k], pieces[k]) for k in whole)
    assert losses == losses2 and len(losses) == 6
    ck = torch.load(tmp_path / "pieces" / "checkpoint.pt", weights_only=True)
    assert {"torch_rng", "python_rng", "numpy_rng", "toy_rng"} <= set(ck) and ck["done"] == 6


def test_the_configuration_is_written_before_the_first_unit_and_the_folder_is_locked(tmp_path):
    out = tmp_path / "run"
    seen = []

    def check(eng, unit):
        if unit == 0:
            assert json.loads((out / "config.json").read_text())["toy"]["lr"] == 0.05
            assert "method: toy" in (out / "config.yaml").read_text()
            seen.append(other_process_opens(out))  # one process trains in a folder

    toy_run(out, 2, Noisy(check=check), sections={"method": "toy", "toy": {"lr": 0.05}})
    assert seen == ["FolderInUseError"] and not (out / "nvsm.lock").exists()
    assert other_process_opens(out) == "opened"  # free again once the run ends


def other_process_opens(out):
    """What another process gets when it opens the run folder ``out``: ``"opened"`` or the error's type."""
    code = (
        "import sys\nfrom nvsm.engine import Engine\ntry:\n    with Engine.open(sys.argv[1]):\n"
        "        print('opened')\nexcept Exception as exc:\n    print(type(exc).__name__)"
    )
    res = subprocess.run([sys.executable, "-c", code, str(out)], capture_output=True, text=True, timeout=120)
    return res.stdout.strip().splitlines()[-1]


def test_the_time_budget_stops_after_a_unit_with_a_checkpoint(tmp_path):
    _, losses = toy_run(tmp_path / "r", 5, max_minutes=1e-9)
    ck = torch.load(tmp_path / "r" / "checkpoint.pt", weights_only=True)
    assert len(losses) == 1 and ck["done"] == 1


def test_the_generators_and_the_gradient_scaler_come_back_from_a_checkpoint(tmp_path):
    scaler = torch.amp.GradScaler("cpu", init_scale=8.0)
    random.seed(1), np.random.seed(2)
    saved = generator_states(torch.device("cpu"), scaler)
    torch.save(saved, tmp_path / "ck.pt")
    want = (random.random(), float(np.random.rand()))
    scaler.load_state_dict({**saved["scaler"], "scale": 2.0})  # the run goes on: the scale moves
    random.random(), np.random.rand()
    restore_generators(torch.load(tmp_path / "ck.pt", weights_only=True), torch.device("cpu"), scaler)
    assert (random.random(), float(np.random.rand())) == want and scaler.get_scale() == 8.0
    with pytest.raises(CheckpointError, match="generator state"):
        restore_generators({"numpy_rng": {"name": "MT19937"}})


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    out = tmp_path_factory.mktemp("eng") / "ds"
    build_synth(
        out, SynthConfig(categories=("car",), n_train=8, n_test=2, scale=0.25, seed=1, procedural=True), progress=False
    )
    return out


def test_a_killed_and_resumed_classifier_trains_as_the_uninterrupted_one(tiny_data, tmp_path, monkeypatch):
    split = Dataset(tiny_data).split("car", "train")
    items = [(split, r) for r in split.records]
    ccfg = ClassifierConfig(steps=5, batch_size=3, pretrained=False, bin_deg=30.0)
    whole = train_classifier(ccfg, items, tmp_path / "whole", progress=False)
    monkeypatch.setattr(cls_mod, "CHECKPOINT_SECONDS", 0.0)  # a checkpoint after every step
    real = cls_mod.ClassifierSteps.run_unit

    def killed_in_step_3(self, eng, unit):
        if unit == 2:
            raise KeyboardInterrupt
        return real(self, eng, unit)

    monkeypatch.setattr(cls_mod.ClassifierSteps, "run_unit", killed_in_step_3)
    with pytest.raises(KeyboardInterrupt):
        train_classifier(ccfg, items, tmp_path / "pieces", progress=False)
    assert torch.load(tmp_path / "pieces" / "checkpoint.pt", weights_only=True)["done"] == 2
    monkeypatch.setattr(cls_mod.ClassifierSteps, "run_unit", real)
    pieces = train_classifier(ccfg, items, tmp_path / "pieces", progress=False)
    a, b = whole.state_dict(), pieces.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    logs = [[json.loads(x) for x in (tmp_path / p / "log.jsonl").read_text().splitlines()] for p in ("whole", "pieces")]
    assert [r["step"] for r in logs[0]] == [1, 5] and [r["loss"] for r in logs[0]] == [r["loss"] for r in logs[1]]
    # a finished run is loaded, not retrained; other settings in its folder are refused
    again = train_classifier(ccfg, items, tmp_path / "whole", progress=False)
    assert all(torch.equal(a[k], again.state_dict()[k]) for k in a)
    with pytest.raises(ValueError, match="different configuration"):
        train_classifier(ClassifierConfig(steps=5, batch_size=3, pretrained=False, lr=1e-3), items, tmp_path / "whole")


def test_nemo_s_run_file_at_the_start_is_the_one_nvsm_train_writes(tiny_data):
    from nvsm.config import RunConfig
    from nvsm.train import TrainConfig, run_file_sections

    cfg = TrainConfig(data=str(tiny_data), category="car", epochs=3, pretrained=False, mesh="car")
    assert yaml.safe_dump(run_file_sections(cfg), sort_keys=False) == RunConfig("nemo", cfg).to_yaml()
