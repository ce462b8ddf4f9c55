"""Data-parallel training (torchrun, gloo on the CPU): two processes train what one process trains.

The equivalence test runs tests/ddp_steps.py in one process and under ``torchrun --nproc-per-node 2``
and compares the parameters, the vertex and clutter banks and batch norm's statistics after two
steps. Breaking one part of the data-parallel step (``ddp_steps.py --break bank|weights|bn``: no sum
over the ranks in the vertex bank's average, unweighted rank losses, per-rank batch norm) makes the
comparison fail by 1e-1 or more (tried by hand), against tolerances of :data:`MARGIN` times the
difference one process shows between 1 and 2 threads, measured in the test (both are float rounding
of one computation in another order), and at least :data:`FLOOR` (relative).
"""

import importlib.util
import json
import logging
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from common import train_flags
from nvsm import dist
from nvsm.cli import main
from nvsm.io import read_jsonl, run_lock
from nvsm.model import PoseModel
from nvsm.train import TrainConfig, train

HERE = Path(__file__).parent
REPO = HERE.parent


def _load_steps():
    spec = importlib.util.spec_from_file_location("ddp_steps", HERE / "ddp_steps.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_PORT")}
    env["PYTHONPATH"] = os.pathsep.join([str(REPO / "src"), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env["OMP_NUM_THREADS"] = "1"
    return env


def torchrun(*args: str, nproc: int = 2, timeout: float = 300, check: bool = True) -> subprocess.CompletedProcess:
    """``torchrun --standalone --nproc-per-node nproc ARGS`` (a free port of its own), this checkout's code;
    with ``check``, a failure raises with its output."""
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc-per-node={nproc}", *args]
    res = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=timeout, cwd=REPO)
    if check and res.returncode != 0:
        raise AssertionError(f"{' '.join(cmd)} failed ({res.returncode}):\n{res.stdout[-3000:]}\n{res.stderr[-6000:]}")
    return res


MARGIN = 100.0
"""How many times the 1-vs-2-thread difference the processes' results may differ from one process's."""
FLOOR = 1e-3
"""The least relative tolerance, for quantities that agree to the last bit under two thread counts:
rounding of another reduction order measured 2e-5..8e-5 on the parameters; a broken part 7e-2..4e-1."""


def relative_error(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> float:
    """``||a - b|| / ||a||`` over all tensors of ``a`` together."""
    num = sum(float(((a[k].double() - b[k].double()) ** 2).sum()) for k in a)
    den = sum(float((a[k].double() ** 2).sum()) for k in a)
    return (num / den) ** 0.5


@pytest.mark.slow
def test_two_processes_train_the_step_of_one(tiny_data, tmp_path):
    """Two steps with global batches of 4 (shards 2 + 2) and 5 (shards 3 + 2) on two gloo ranks give
    the parameters, banks and batch-norm statistics of one process with the same batches."""
    steps = _load_steps()
    sizes = ("4", "5")
    proc = subprocess.Popen(  # the two ranks, while this process computes the one-process reference
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node=2"]
        + [str(HERE / "ddp_steps.py"), str(tiny_data), str(tmp_path / "two.pt"), *sizes],
        env=_env(),
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = {int(b): steps.run_steps(str(tiny_data), int(b)) for b in sizes}
        torch.set_num_threads(2)  # the rounding spread the tolerances are made of
        spread = {int(b): steps.run_steps(str(tiny_data), int(b)) for b in sizes}
    finally:
        torch.set_num_threads(threads)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, f"torchrun failed:\n{out[-3000:]}\n{err[-6000:]}"
    ranks = [torch.load(tmp_path / f"two.pt.rank{r}", weights_only=False) for r in (0, 1)]
    assert [r["world_size"] for r in ranks] == [2, 2]
    for b, ref in one.items():
        trained = set(ref["update"])
        buffers = [k for k in ref["state"] if k not in trained]
        assert any(k.startswith("memory.") for k in buffers) and any(k.endswith("running_var") for k in buffers)
        alt = spread[int(b)]
        update_tol = max(MARGIN * relative_error(ref["update"], alt["update"]), FLOOR)
        for rank in ranks:
            got = rank["results"][b]
            # the parameters moved as in one process (measured: 2e-5..8e-5; broken parts: 7e-2..4e-1)
            assert relative_error(ref["update"], got["update"]) < update_tol, b
            for k in buffers:
                want, have = ref["state"][k], got["state"][k]
                if want.dtype.is_floating_point:
                    scale = max(1.0, float(want.abs().max()))
                    tol = max(MARGIN * float((want - alt["state"][k]).abs().max()), FLOOR * scale)
                    assert float((want - have).abs().max()) <= tol, (b, k)
                else:
                    assert torch.equal(want, have), (b, k)  # vertex counts, clutter pointer and fill, BN counters
            assert got["stats"].keys() == ref["stats"].keys()
            for k, v in ref["stats"].items():
                tol = max(MARGIN * abs(alt["stats"][k] - v), FLOOR * max(1.0, abs(v)))
                assert abs(got["stats"][k] - v) <= tol, (b, k)
        assert int(ref["state"]["clutter.filled"]) == 2 * b * 4  # both steps' background features, every rank's
    # the ranks hold the same model
    for b in one:
        s0, s1 = (r["results"][b]["state"] for r in ranks)
        assert all(torch.equal(s0[k], s1[k]) for k in s0), b


@pytest.mark.slow
def test_torchrun_nvsm_train_resumes_in_one_process_and_evaluates(tiny_data, tmp_path):
    """``torchrun --nproc-per-node 2 -m nvsm train --method nemo`` stops on every rank when the folder is
    in use, trains (rank 0 alone writes); the run resumes in one process for a second epoch and evaluates."""
    run = tmp_path / "run"
    opts = ["--data", str(tiny_data), "--category", "car", *train_flags(batch_size=5), "--no-progress"]
    train = ["-m", "nvsm", "train", "--method", "nemo", "--out", str(run), "--epochs", "1", *opts]
    with run_lock(run):  # another process holds the folder: rank 0 says so and every rank stops
        refused = torchrun(*train, check=False)
    assert refused.returncode != 0 and "in use by another `nvsm train`" in refused.stderr
    assert "[rank 1] nvsm: " in refused.stderr and "rank 0 could not open the run folder" in refused.stderr
    assert not run.exists()
    res = torchrun(*train)
    lines = res.stderr.splitlines()  # rank 1 logs warnings only (here: its random backbone), with its rank
    assert any(x.startswith("WARNING [rank 1] nvsm.backbones") for x in lines)
    assert not any(x.startswith("INFO [rank 1]") for x in lines) and any(x.startswith("INFO nvsm.train") for x in lines)
    files = ["checkpoint.pt", "config.json", "config.yaml", "log.jsonl", "model.pt"]
    assert sorted(p.name for p in run.iterdir()) == files
    conf = json.loads((run / "config.json").read_text())
    assert conf["parallel"] == {"world_size": 2, "rank_seeds": [dist.rank_seed(0, 0), dist.rank_seed(0, 1)]}
    assert [r["epoch"] for r in read_jsonl(run / "log.jsonl")] == [1]
    # one process continues the two-process run (the checkpoint holds the global state only)
    assert main(["train", "--method", "nemo", "--out", str(run), "--epochs", "2", *opts]) == 0
    rows = read_jsonl(run / "log.jsonl")
    assert [r["epoch"] for r in rows] == [1, 2] and all(r["loss"] > 0 for r in rows)
    assert "parallel" not in json.loads((run / "config.json").read_text())
    model, ck = PoseModel.load(run / "model.pt", method="nemo", category="car")
    assert int(model.memory.count.sum()) > 0 and int(model.clutter.filled) == 64
    assert main(["eval", "--run", str(run), "--data", str(tiny_data), "--steps", "2", "--no-progress"]) == 0
    assert any(p.name.startswith("eval_") and p.suffix == ".json" for p in run.iterdir())


def test_other_commands_and_methods_refuse_torchrun(tiny_data, tmp_path, monkeypatch, caplog):
    """Under WORLD_SIZE > 1 only `nvsm train --method nemo|nvsm` runs; the rest says to launch without torchrun
    (NVSM under torchrun: tests/test_ddp_nvsm.py)."""
    monkeypatch.setenv("WORLD_SIZE", "2")
    with caplog.at_level(logging.ERROR):
        assert main(["eval", "--run", str(tmp_path / "r"), "--data", str(tiny_data)]) == 2
    assert "nvsm eval runs in one process; launch it without torchrun" in caplog.text
    caplog.clear()
    for method in ("anchors",):
        with caplog.at_level(logging.ERROR):
            code = main(
                ["train", "--method", method, "--out", str(tmp_path / method), "--data", str(tiny_data)]
                + ["--category", "car", "--no-pretrained", "--no-progress"]
            )
        assert code == 2 and f"--method {method} runs in one process" in caplog.text, method
        assert not (tmp_path / method).exists()
        caplog.clear()


def test_a_global_batch_smaller_than_the_world_is_refused(tiny_data, tmp_path, monkeypatch):
    """Every rank needs an image of each global batch: 3 images over 4 processes stop before training."""
    monkeypatch.setattr(dist, "world_size", lambda: 4)  # what train() sees under a 4-process group
    cfg = TrainConfig(data=str(tiny_data), category="car", batch_size=3, pretrained=False, dim=16, n_vertices=300)
    with pytest.raises(ValueError, match="batch_size: a global batch of 3 images cannot be split over 4 processes"):
        train(cfg, tmp_path / "run", progress=False)
    assert not (tmp_path / "run").exists()
