"""Throughput of data-parallel NeMo training on the CPU: the same training steps as one process with
T threads and as ``torchrun`` with P processes of T / P threads each (default: 1 x 2 against 2 x 1).

    python benchmarks/ddp_throughput.py [--steps 100] [--batch 16] [--scale 0.5] [--data DIR] [--out DIR]

Both runs are ``nvsm train --method nemo`` with the library's default model (effnet-lite0 with its
ImageNet weights, 128 channels, 1000 vertices) on ``--batch`` labelled images of the rendered cars
(``--shots`` = ``--batch``: one step of the whole global batch per epoch, ``--steps`` epochs), built
with ``nvsm data synth --procedural`` at crop scale ``--scale`` unless ``--data`` names a dataset.
Steps per second come from each run's ``log.jsonl`` (its ``seconds``: the training loop, model
building and data loading before it left out). Prints one JSON object with both rates, their ratio
(torchrun over one process), each run's last loss (the same training: equal up to float rounding)
and the machine's 1-minute load average before and after each run. On a shared machine the figure
moves with the others' load: compare within one call only.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from nvsm.data.synth import SynthConfig, build_synth
from nvsm.io import json_text, machine, read_jsonl


def _run(cmd: list[str], threads: int, out: Path) -> dict:
    """Run one training command with ``threads`` threads per process; its log's rate."""
    env = {k: v for k, v in os.environ.items() if k not in ("RANK", "WORLD_SIZE", "LOCAL_RANK")}
    env["OMP_NUM_THREADS"] = str(threads)
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    res = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({res.returncode}):\n{res.stderr[-4000:]}")
    rows = read_jsonl(out / "log.jsonl")
    secs = float(rows[-1]["seconds"])
    return {
        "steps": len(rows),
        "train_seconds": round(secs, 1),
        "wall_seconds": round(wall, 1),
        "steps_per_second": round(len(rows) / secs, 4),
        "last_loss": round(float(rows[-1]["loss"]), 4),
        "load_average_1min": [round(load, 2), round(os.getloadavg()[0], 2)],  # before, after: others' work
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=100, help="training steps of each run")
    ap.add_argument("--batch", type=int, default=16, help="the global batch")
    ap.add_argument("--scale", type=float, default=0.5, help="crop scale of the rendered cars (without --data)")
    ap.add_argument("--threads", type=int, default=2, help="threads of the one process (T)")
    ap.add_argument("--processes", type=int, default=2, help="torchrun processes (P), T / P threads each")
    ap.add_argument("--data", default=None, help="a dataset with cars (default: rendered here)")
    ap.add_argument("--out", default=None, help="where the runs go (default: a temporary folder)")
    a = ap.parse_args()
    if a.threads % a.processes:
        raise SystemExit(f"--threads {a.threads} must be a multiple of --processes {a.processes}")
    out = Path(a.out or tempfile.mkdtemp(prefix="ddp_throughput_"))
    data = Path(a.data) if a.data else out / "data"
    if a.data is None and not (data / "dataset.json").exists():
        build_synth(
            data,
            SynthConfig(categories=("car",), n_train=a.batch, n_test=1, scale=a.scale, seed=0, procedural=True),
            progress=False,
        )
    train = ["-m", "nvsm", "train", "--method", "nemo", "--data", str(data), "--category", "car"]
    train += ["--shots", str(a.batch), "--batch-size", str(a.batch), "--epochs", str(a.steps), "--no-progress"]
    one = _run([sys.executable, *train, "--out", str(out / "one")], a.threads, out / "one")
    launcher = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc-per-node={a.processes}"]
    par = _run([*launcher, *train, "--out", str(out / "torchrun")], a.threads // a.processes, out / "torchrun")
    print(
        json_text(
            {
                "command": "python benchmarks/ddp_throughput.py " + " ".join(sys.argv[1:]),
                "data": str(data),
                "batch": a.batch,
                "one_process": {"processes": 1, "threads": a.threads, **one},
                "torchrun": {"processes": a.processes, "threads_each": a.threads // a.processes, **par},
                "throughput_torchrun_over_one": round(par["steps_per_second"] / one["steps_per_second"], 3),
                "machine": machine(),
                "runs": str(out),
            },
            indent=1,
        )
    )


if __name__ == "__main__":
    main()
