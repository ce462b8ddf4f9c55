"""The run folder (nvsm.run.RunDir): one checkpoint schema (old ones read), the log cut back to the
checkpoint, refusal of a changed configuration, finished runs left alone, and the lock."""

import json

import pytest
import torch

import nvsm
from nvsm.io import FolderInUseError, save_checkpoint
from nvsm.run import CHECKPOINT_FORMAT, CHECKPOINT_KEYS, RunDir


def tiny():
    model = torch.nn.Linear(3, 2)
    return model, torch.optim.Adam(model.parameters(), lr=0.1)


def test_checkpoint_roundtrip_and_restore(tmp_path):
    model, opt = tiny()
    with RunDir.open(tmp_path / "run", unit="round", log_name="em_log.jsonl") as run:
        torch.manual_seed(5)
        rng = torch.get_rng_state()
        run.save_checkpoint(model, opt, 3, 12.5, warmed_up=True)
        ck = run.load_checkpoint()
        assert set(CHECKPOINT_KEYS) <= set(ck) and ck["format"] == CHECKPOINT_FORMAT
        assert (ck["done"], ck["unit"], ck["seconds"], ck["warmed_up"]) == (3, "round", 12.5, True)
        for r in (1, 2, 3, 4):
            run.log_row({"round": r, "loss": float(r)})
        other, opt2 = tiny()
        torch.rand(10)  # moves the RNG; restore puts the checkpoint's state back
        assert run.restore(ck, other, opt2) == (3, 12.5)
        assert torch.equal(torch.get_rng_state(), rng)
        assert torch.equal(other.weight, model.weight)
        assert [row["round"] for row in run.read_log()] == [1, 2, 3]  # round 4 logged after the checkpoint: redone
        assert run.restore(None, other, opt2) == (0, 0.0) and not run.log_path.exists()  # no checkpoint: a fresh log


@pytest.mark.parametrize(
    "unit,legacy", [("epoch", {"epoch": 4, "train_seconds": 9.0}), ("round", {"round": 4, "seconds": 9.0})]
)
def test_checkpoints_from_before_the_schema_are_read(tmp_path, unit, legacy):
    model, opt = tiny()
    run = RunDir(tmp_path, unit=unit)
    save_checkpoint(
        {"state": model.state_dict(), "optimizer": opt.state_dict(), "torch_rng": torch.get_rng_state(), **legacy},
        run.checkpoint_path,
    )
    ck = run.load_checkpoint()
    assert (ck["done"], ck["seconds"], ck["unit"], ck["format"]) == (4, 9.0, unit, CHECKPOINT_FORMAT)
    assert unit not in ck


def test_changed_configuration_is_refused_and_finished_runs_are_left_alone(tmp_path):
    model, opt = tiny()
    resolved = {"train": {"lr": 0.1, "epochs": 2, "device": "cpu"}, "n": 3}
    run = RunDir(tmp_path)
    run.write_config(resolved)
    run.save_checkpoint(model, opt, 2, 1.0)
    assert json.loads(run.config_path.read_text()) == {**resolved, "nvsm_version": nvsm.__version__}
    free = ("epochs", "device")
    assert run.resume({"train": {**resolved["train"], "epochs": 5, "device": "cuda"}}, ("train",), free, 5) is not None
    assert not run.finished  # more epochs asked for: it resumes
    with pytest.raises(ValueError, match=r"different configuration \(train: \['lr'\]\)"):
        run.resume({"train": {**resolved["train"], "lr": 0.2}}, ("train",), free, 2)
    with pytest.raises(ValueError, match="more than the 1 asked for"):
        run.resume(resolved, ("train",), free, 1)  # 2 epochs done, no model.pt
    (tmp_path / "model.pt").write_bytes(b"")
    run.resume(resolved, ("train",), free, 2)
    assert run.finished


def test_open_refuses_a_file_and_a_held_folder(tmp_path):
    (tmp_path / "f").write_text("x")
    with pytest.raises(ValueError, match="is a file"):
        with RunDir.open(tmp_path / "f"):
            pass
    with RunDir.open(tmp_path / "run"):
        # the lock is per process; another process's lock (a live pid) is refused
        (tmp_path / "other").mkdir()
        (tmp_path / "other" / "nvsm.lock").write_text("1\n")
        with pytest.raises(FolderInUseError):
            with RunDir.open(tmp_path / "other"):
                pass


def test_a_setting_added_after_the_run_resumes_at_its_default_and_is_refused_otherwise(tmp_path):
    model, opt = tiny()
    saved = {"train": {"lr": 0.1, "epochs": 2}}  # written by a version without "freeze"
    run = RunDir(tmp_path)
    run.write_config(saved)
    run.save_checkpoint(model, opt, 1, 1.0)
    defaults = {"train": {"lr": 0.5, "freeze": (2, 3)}}
    assert run.resume({"train": {"lr": 0.1, "epochs": 2, "freeze": (2, 3)}}, ("train",), (), 2, "cpu", defaults)
    with pytest.raises(ValueError, match=r"different configuration \(train: \['freeze'\]\)"):
        run.resume({"train": {"lr": 0.1, "epochs": 2, "freeze": (1,)}}, ("train",), (), 2, "cpu", defaults)
    with pytest.raises(ValueError, match=r"different configuration \(train: \['freeze'\]\)"):
        run.resume({"train": {"lr": 0.1, "epochs": 2, "freeze": (2, 3)}}, ("train",), (), 2)  # no defaults given
    with pytest.raises(ValueError, match=r"different configuration \(train: \['lr'\]\)"):  # saved value still counts
        run.resume({"train": {"lr": 0.5, "epochs": 2, "freeze": (2, 3)}}, ("train",), (), 2, "cpu", defaults)
