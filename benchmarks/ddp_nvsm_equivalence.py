"""NVSM in one process against NVSM under ``torchrun``: how far apart each round's pseudo-labels are.

    python benchmarks/ddp_nvsm_equivalence.py [--processes 2] [--rounds 3] [--no-pretrained] [--data DIR] [--out DIR]

Both runs are ``nvsm train --method nvsm`` with the tiny settings of tests/test_ddp_nvsm.py (3
labels, 16 channels, 300 vertices, global batch 4, one warm-up step, 2 training steps a round, one
elevation, 3 refinement steps) on the rendered cars (8 training images: 3 labelled, 5 unlabelled;
``nvsm data synth --procedural`` at crop scale 0.25 unless ``--data`` names a dataset), one in one
process and one as
``torchrun --standalone --nproc-per-node P -m nvsm``, each on one thread per process. Prints one JSON
object: per round, whether both runs pseudo-labelled the same images in the same order, and the
largest difference of their poses (radians) and calibrated scores (``rounds/round_XX.json``). The
ImageNet trunk (default) is well-conditioned; with ``--no-pretrained`` (a random trunk) the rounds
after training move apart by the training's float rounding, amplified.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from nvsm.data.synth import SynthConfig, build_synth
from nvsm.io import json_text, machine

TINY = [
    "--category", "car", "--shots", "3", "--batch-size", "4", "--dim", "16", "--n-vertices", "300",
    "--clutter-size", "64", "--bg-per-image", "4", "--steps-per-round", "2", "--elevation-offsets-deg", "0",
    "--refine-steps", "3", "--warmup-steps", "1", "--no-progress",
]  # fmt: skip
"""The settings of tests/test_ddp_nvsm.py."""


def _run(cmd: list[str]) -> None:
    env = {k: v for k, v in os.environ.items() if k not in ("RANK", "WORLD_SIZE", "LOCAL_RANK")}
    env["OMP_NUM_THREADS"] = "1"
    res = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if res.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({res.returncode}):\n{res.stderr[-4000:]}")


def _labels(run: Path, rnd: int) -> list[dict]:
    return json.loads((run / "rounds" / f"round_{rnd:02d}.json").read_text())["pseudo_labels"]


def compare(one: Path, many: Path, rounds: int) -> list[dict]:
    """Per round: ``{"round", "n_pseudo", "same_images", "max_pose_diff_rad", "max_score_diff"}``."""
    out = []
    for rnd in range(1, rounds + 1):
        a, b = _labels(one, rnd), _labels(many, rnd)
        same = [p["id"] for p in a] == [p["id"] for p in b]
        pose = max((abs(u - v) for p, q in zip(a, b) for u, v in zip(p["pose"], q["pose"])), default=0.0)
        score = max((abs(p["score"] - q["score"]) for p, q in zip(a, b)), default=0.0)
        out.append(
            {
                "round": rnd,
                "n_pseudo": [len(a), len(b)],
                "same_images": same,
                "max_pose_diff_rad": float(f"{pose:.3g}") if same else None,
                "max_score_diff": float(f"{score:.3g}") if same else None,
            }
        )
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--processes", type=int, default=2, help="torchrun processes")
    ap.add_argument("--rounds", type=int, default=3, help="EM rounds of each run")
    ap.add_argument("--no-pretrained", action="store_true", help="a random trunk instead of the ImageNet one")
    ap.add_argument("--data", default=None, help="a dataset with cars (default: rendered here)")
    ap.add_argument("--out", default=None, help="where the runs go (default: a temporary folder)")
    args = ap.parse_args()
    if args.processes < 2:
        raise SystemExit(f"--processes: at least 2, got {args.processes}")
    if args.rounds < 1:
        raise SystemExit(f"--rounds: at least 1, got {args.rounds}")
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(args.out) if args.out else Path(tmp)
        data = Path(args.data) if args.data else root / "data"
        if not args.data and not data.exists():
            build_synth(
                data,
                SynthConfig(categories=("car",), n_train=8, n_test=3, scale=0.25, seed=2, procedural=True),
                progress=False,
            )
        opts = ["train", "--method", "nvsm", "--data", str(data), *TINY, "--rounds", str(args.rounds)]
        opts += ["--no-pretrained"] if args.no_pretrained else []
        one, many = root / "one", root / f"torchrun{args.processes}"
        for run in (one, many):
            if run.exists():
                raise SystemExit(f"--out: {run} exists; choose another --out")
        _run([sys.executable, "-m", "nvsm", *opts, "--out", str(one)])
        torchrun = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc-per-node={args.processes}"]
        _run([*torchrun, "-m", "nvsm", *opts, "--out", str(many)])
        result = {
            "command": "python benchmarks/ddp_nvsm_equivalence.py " + " ".join(sys.argv[1:]),
            "machine": machine(),
            "processes": args.processes,
            "trunk": "random" if args.no_pretrained else "imagenet",
            "rounds": compare(one, many, args.rounds),
        }
        print(json_text(result, indent=2))


if __name__ == "__main__":
    main()
