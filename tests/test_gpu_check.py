"""benchmarks/gpu_check.py runs end to end in its CPU tiny mode (so that the prepared GPU check
cannot rot while no GPU runs it), also through benchmarks/gpu_check.sh, and refuses a device this
machine lacks. The first run is in this process (its pytest stage in a fresh one), so the rendered
backgrounds other tests decoded are reused; the second, through the wrapper, reuses its data."""

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "gpu_check.py"


@pytest.fixture(scope="module")
def gpu_check():
    spec = importlib.util.spec_from_file_location("gpu_check", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def run_check(gpu_check, capsys, *args: str) -> tuple[int, str, str]:
    rc = gpu_check.main(list(args))
    out = capsys.readouterr()
    return rc, out.out, out.err


@pytest.mark.slow
def test_tiny_cpu_check(gpu_check, capsys, tmp_path):
    rc, out, err = run_check(gpu_check, capsys, "--device", "cpu", "--tiny", "--out", str(tmp_path / "gc"))
    assert rc == 0, err[-3000:]
    rep = json.loads(out)
    assert rep == json.loads((tmp_path / "gc" / "gpu_check.json").read_text())
    assert rep["ok"] and rep["device"] == "cpu" and rep["device_name"] is None and rep["tiny"]
    # the pytest stage ran the cuda-marked tests: skipped here, each counted
    t = rep["tests"]
    assert t["returncode"] == 0 and t["tests"] >= 3 and t["failures"] == t["errors"] == 0
    assert t["skipped"] == (0 if torch.cuda.is_available() else t["tests"])
    assert rep["data"] == {"path": str(tmp_path / "gc" / "data"), "built": True, "source": "procedural"}
    for name in ("nemo", "nvsm"):
        ev = rep[name]["eval_l0"]
        assert ev["n_images"] == 2 and ev["failed"] == 0 and ev["amp"] is False
        assert ev["pose_images_per_s"] > 0 and ev["feature_images_per_s"] > 0
        assert 0.0 <= ev["acc_pi_18"] <= ev["acc_pi_6"] <= 1.0 and 0.0 <= ev["median_error_deg"] <= 180.0
        assert (tmp_path / "gc" / name / "model.pt").exists()
    assert rep["nemo"]["epochs"] == 2 and rep["nemo"]["train_images"] == 2 * 3  # 3 labels, one step per epoch
    assert rep["nemo"]["train_images_per_s"] > 0 and rep["nemo"]["wall_seconds"] >= rep["nemo"]["train_loop_seconds"]
    nv = rep["nvsm"]
    assert nv["rounds"] == 1 and nv["train_images"] == 2 * min(4, 3 + nv["pseudo_labels"][0])  # 2 steps
    stages = {"tests", "data", "nemo_train", "nvsm_train", "nemo_eval", "nvsm_eval", "total"}
    assert set(rep["seconds"]) == stages and rep["seconds"]["total"] >= rep["seconds"]["nemo_train"]
    # a second run reuses the data and trains afresh (a finished run folder is not just reloaded)
    first = {n: (tmp_path / "gc" / n / "model.pt").stat().st_mtime_ns for n in ("nemo", "nvsm")}
    wrapper = subprocess.run(  # through the shell wrapper, in a fresh interpreter
        ["bash", str(ROOT / "benchmarks" / "gpu_check.sh"), "--device", "cpu", "--tiny", "--no-tests"]
        + ["--out", str(tmp_path / "gc")],
        env=dict(os.environ, PYTHON=sys.executable, OMP_NUM_THREADS=str(torch.get_num_threads())),  # as this process
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert wrapper.returncode == 0, wrapper.stderr[-3000:]
    rep2 = json.loads(wrapper.stdout)
    assert rep2["data"]["built"] is False and "tests" not in rep2
    assert all((tmp_path / "gc" / n / "model.pt").stat().st_mtime_ns != t for n, t in first.items())
    assert rep2["nemo"]["eval_l0"]["median_error_deg"] == rep["nemo"]["eval_l0"]["median_error_deg"]  # seeded


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_check_refuses_cuda_without_cuda(gpu_check, capsys, tmp_path):
    rc, _, err = run_check(gpu_check, capsys, "--tiny", "--out", str(tmp_path / "gc"))  # --device cuda: the default
    assert rc == 2 and "--device" in err and "CUDA is not available" in err
    assert not (tmp_path / "gc").exists()
