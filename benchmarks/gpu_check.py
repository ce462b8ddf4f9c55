"""The prepared GPU check (issue 19, item 5): CUDA tests, then the demo's car models trained and
evaluated on the GPU, in one JSON.

    python benchmarks/gpu_check.py [--device cuda] [--data data/synth-quick] [--out runs/gpu_check]
    python benchmarks/gpu_check.py --device cpu --tiny --out /tmp/gc      # seconds: the script's own test

Stages (each timed; the whole aims at ``--budget-minutes``, 8 by default, on one GPU):

1. ``tests``: ``python -m pytest -q -m cuda tests`` (the tests that need a GPU; they skip without one),
   counted from its JUnit XML;
2. ``data``: ``--data`` if it holds a dataset, else the demo's quick car data is built there
   (``nvsm demo --quick``'s: 160 training and 40 test images per occlusion level) from the Debian
   car models when they are installed, or from the procedural cars otherwise (both render with
   moderngl on EGL; a machine without EGL needs the data built elsewhere and copied, see
   docs/gpu.md); the JSON says which;
3. ``nemo`` and ``nvsm``: the demo's quick NeMo (40 one-step epochs on 7 labels) and NVSM (2 EM
   rounds of 25 steps) trained on ``--device``, then evaluated on the test split's L0 images there
   (the default schedule: 144 initial poses, 30 Adam steps), as ``nvsm demo --quick`` does.

Prints one JSON object: the machine, each stage's seconds, the tests' counts, training images per
second (NeMo: labelled images seen over its training loop's time, from ``log.jsonl``; NVSM: images
trained on over the EM rounds' time, feature extraction and matching included, from
``em_log.jsonl``; both logs count time in 0.1 s), pose-estimation and feature-extraction images per second, and the
accuracies (Acc@pi/6, Acc@pi/18, median error) of both models. ``--tiny`` shrinks every stage
(8 + 2 procedural images, random 16-channel models, 2 steps) so that the whole runs in seconds on a CPU;
its figures mean nothing. Exit status: 0 when every stage ran and no test failed, 1 otherwise, 2
for a bad argument (e.g. ``--device cuda`` without CUDA).
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import torch

from nvsm.data.assets import missing_requirements
from nvsm.data.format import Dataset
from nvsm.data.synth import SynthConfig, build_synth
from nvsm.demo import PROFILES
from nvsm.devices import check_device
from nvsm.evaluation import evaluate
from nvsm.io import json_text, machine, read_jsonl
from nvsm.model import PoseModel
from nvsm.nvsm import NVSMConfig, train_nvsm
from nvsm.pose import PoseConfig
from nvsm.train import TrainConfig, train

ROOT = Path(__file__).resolve().parents[1]
TINY_MODEL = dict(pretrained=False, dim=16, n_vertices=300, clutter_size=64, bg_per_image=4, batch_size=4)


def run_tests(tiny: bool, timeout: float) -> dict[str, Any]:
    """``pytest -m cuda`` in a fresh interpreter; its counts from the JUnit XML (``tiny``: only
    tests/test_devices.py, so that the CPU check stays short)."""
    target = str(ROOT / "tests" / ("test_devices.py" if tiny else ""))
    with tempfile.TemporaryDirectory() as tmp:
        xml = Path(tmp) / "junit.xml"
        cmd = [
            sys.executable,
            "-m",
            "pytest",
            "-q",
            "-m",
            "cuda",
            "-p",
            "no:cacheprovider",
            f"--junitxml={xml}",
            target,
        ]
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT / "src"), os.environ.get("PYTHONPATH", "")]))
        try:
            proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)
        except subprocess.TimeoutExpired:
            return {"command": " ".join(cmd[1:]), "returncode": None, "error": f"timed out after {timeout:.0f} s"}
        out: dict[str, Any] = {"command": "python " + " ".join(cmd[1:-2] + [cmd[-1]]), "returncode": proc.returncode}
        if xml.exists():
            suite = ET.parse(xml).getroot()
            suite = suite if suite.tag == "testsuite" else suite.find("testsuite")
            n = {k: int(suite.get(k, 0)) for k in ("tests", "failures", "errors", "skipped")}
            out.update(n, passed=n["tests"] - n["failures"] - n["errors"] - n["skipped"])
        if proc.returncode not in (0, 5):  # 5: no test collected
            out["tail"] = (proc.stdout + proc.stderr)[-2000:]
    return out


def ensure_data(path: Path, tiny: bool) -> dict[str, Any]:
    """Reuse the dataset in ``path`` or build the demo's quick car data there (``tiny``: 8 + 2 images)."""
    if (path / "dataset.json").exists():
        return {"path": str(path), "built": False, "source": Dataset(path).meta.get("source")}
    if tiny:
        cfg = SynthConfig(categories=("car",), n_train=8, n_test=2, scale=0.25, seed=1, procedural=True)
    else:
        quick = PROFILES["quick"]
        procedural = bool(missing_requirements(("car",)))  # the Debian car models are not installed
        cfg = SynthConfig(categories=("car",), n_train=quick.data_train, n_test=quick.data_test, procedural=procedural)
    build_synth(path, cfg, progress=False)
    return {"path": str(path), "built": True, "source": "procedural" if cfg.procedural else "synthetic"}


def accuracy(res: dict[str, Any]) -> dict[str, Any]:
    """The demo's accuracies from an evaluation (L0: the images evaluated)."""
    o = res["overall"]
    return {
        "acc_pi_6": o["acc_pi_6"],
        "acc_pi_18": o["acc_pi_18"],
        "median_error_deg": o["median_error_deg"],
        "n_images": res["n_images"],
    }


def eval_l0(run: Path, data: Path, device: str, pose: PoseConfig) -> dict[str, Any]:
    model, _ = PoseModel.load(run / "model.pt")
    split = Dataset(data).split("car", "test")
    recs = [r for r in split.records if r.occlusion_level == 0]
    t = time.perf_counter()
    res = evaluate(model, split, pose, device=device, progress=False, records=recs)
    spi = res["seconds_per_image"]
    return {
        "seconds": round(time.perf_counter() - t, 2),
        "pose_images_per_s": 1.0 / spi["pose"] if spi["pose"] > 0 else None,
        "feature_images_per_s": 1.0 / spi["features"] if spi["features"] > 0 else None,
        "amp": res["amp"],
        "failed": len(res["failed"]),
        **accuracy(res),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--device", default="cuda", help="where to train and evaluate (default cuda)")
    ap.add_argument("--data", default=None, help="dataset folder (default data/synth-quick; built if missing)")
    ap.add_argument(
        "--out", default="runs/gpu_check", help="gpu_check.json and the run folders nemo/ and nvsm/ (replaced)"
    )
    ap.add_argument("--tiny", action="store_true", help="seconds on a CPU: tiny data and models (figures meaningless)")
    ap.add_argument("--budget-minutes", type=float, default=8.0, help="the time the check aims at (default 8)")
    ap.add_argument("--no-tests", action="store_true", help="skip the pytest -m cuda stage")
    ap.add_argument("--random-init", action="store_true", help="no ImageNet weights (when they are not installed)")
    args = ap.parse_args(argv)
    try:
        check_device(args.device, "--device")
    except ValueError as exc:
        print(f"gpu_check: {exc}", file=sys.stderr)
        return 2
    t_start = time.perf_counter()
    budget = 60.0 * args.budget_minutes
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    data = Path(args.data) if args.data else (out / "data" if args.tiny else ROOT / "data" / "synth-quick")
    report: dict[str, Any] = {
        "command": "python benchmarks/gpu_check.py " + " ".join(sys.argv[1:] if argv is None else argv),
        "device": args.device,
        "device_name": torch.cuda.get_device_name(torch.device(args.device))
        if torch.device(args.device).type == "cuda"
        else None,
        "tiny": args.tiny,
        "machine": machine(),
        "seconds": {},
    }
    ok = True

    def stage(name: str, t0: float) -> None:
        report["seconds"][name] = round(time.perf_counter() - t0, 2)

    if not args.no_tests:
        t = time.perf_counter()
        report["tests"] = run_tests(args.tiny, timeout=min(240.0, 0.4 * budget))
        ok &= report["tests"].get("returncode") in (0, 5)
        stage("tests", t)
    t = time.perf_counter()
    report["data"] = ensure_data(data, args.tiny)
    stage("data", t)

    quick = PROFILES["quick"]
    base = dict(data=str(data), category="car", shots=3 if args.tiny else 7, seed=0, split_seed=0, device=args.device)
    if args.tiny:
        base.update(TINY_MODEL)
    elif args.random_init:
        base["pretrained"] = False
    pose = PoseConfig(steps=2) if args.tiny else PoseConfig()
    left = max(1.0, (budget - (time.perf_counter() - t_start)) / 60.0)

    for name in ("nemo", "nvsm"):  # trained afresh: a finished run folder would only be reloaded
        if (out / name).is_dir():
            shutil.rmtree(out / name)
    # NeMo: the demo's quick schedule (one step per epoch: shots <= batch size)
    t = time.perf_counter()
    epochs = 2 if args.tiny else quick.nemo_steps
    nemo_dir = out / "nemo"
    cfg = TrainConfig(method="nemo", epochs=epochs, max_minutes=0.3 * left, **base)
    train(cfg, nemo_dir, progress=False)
    secs = time.perf_counter() - t
    stage("nemo_train", t)
    rows = read_jsonl(nemo_dir / "log.jsonl")  # per epoch; "seconds": the training loop's, cumulative
    seen = rows[-1]["epoch"] * min(cfg.batch_size, cfg.shots)
    loop = rows[-1]["seconds"]
    report["nemo"] = {
        "epochs": rows[-1]["epoch"],
        "train_images": seen,
        "train_images_per_s": seen / loop if loop > 0 else seen / secs,
        "train_loop_seconds": loop,
        "wall_seconds": round(secs, 2),
    }

    t = time.perf_counter()
    rounds = 1 if args.tiny else quick.nvsm_rounds
    steps = 2 if args.tiny else quick.nvsm_steps_per_round
    ncfg = NVSMConfig(rounds=rounds, steps_per_round=steps, **({"elevation_offsets_deg": (0.0,)} if args.tiny else {}))
    ncfg_train = TrainConfig(method="nvsm", max_minutes=0.4 * left, **base)
    train_nvsm(ncfg_train, ncfg, out / "nvsm", progress=False)
    secs = time.perf_counter() - t
    stage("nvsm_train", t)
    em = read_jsonl(out / "nvsm" / "em_log.jsonl")  # per round; "seconds": cumulative, matching included
    n_img = sum(steps * min(ncfg_train.batch_size, ncfg_train.shots + r["n_pseudo"]) for r in em)
    loop = em[-1]["seconds"]
    report["nvsm"] = {
        "rounds": len(em),
        "pseudo_labels": [r["n_pseudo"] for r in em],
        "train_images": n_img,
        "train_images_per_s_with_matching": n_img / loop if loop > 0 else n_img / secs,
        "train_loop_seconds": loop,
        "wall_seconds": round(secs, 2),
    }

    for name in ("nemo", "nvsm"):
        t = time.perf_counter()
        report[name]["eval_l0"] = eval_l0(out / name, data, args.device, pose)
        stage(f"{name}_eval", t)
    total = time.perf_counter() - t_start
    report["seconds"]["total"] = round(total, 2)
    report["within_budget"] = total <= budget
    report["ok"] = bool(ok)
    text = json_text(report, indent=2)
    (out / "gpu_check.json").write_text(text + "\n")
    print(text)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
