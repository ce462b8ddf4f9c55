"""Throughput of ``nvsm bench --parallel``: one process with every thread against several processes
sharing the threads out, on the training step every bench method spends its time in.

    python benchmarks/parallel_runs.py [--backbone effnet-lite0] [--batch 16] [--size 256] [--steps 6]

Times a forward and backward pass plus an Adam step of the backbone (random weights unless the
ImageNet weights are installed; the cost is the same) on a ``--batch`` x 3 x ``--size`` x ``--size``
batch: first one process with all of torch's threads, then ``P`` processes at once (``P`` = the
thread count, one thread each), each running the same steps. Prints one JSON object: seconds per
step in each setting and the throughput of the processes relative to the single process (steps
per second over all processes / steps per second of the one). Noisy shared machines: compare within
one call.
"""

from __future__ import annotations

import argparse
import multiprocessing
import time

import torch

from nvsm.io import json_text


def _steps(backbone: str, batch: int, size: int, steps: int, threads: int) -> float:
    """Seconds per training step after two warm-up steps."""
    from nvsm.backbones import build_backbone

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    try:
        model = build_backbone(backbone, pretrained=True)
    except Exception:  # no offline weights: the same network, random weights
        model = build_backbone(backbone, pretrained=False)
    opt = torch.optim.Adam(model.parameters(), 1e-4)
    x = torch.randn(batch, 3, size, size)
    for i in range(2 + steps):
        if i == 2:
            t0 = time.perf_counter()
        model(x).float().mean().backward()
        opt.step()
        opt.zero_grad()
    return (time.perf_counter() - t0) / steps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--backbone", default="effnet-lite0")
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--steps", type=int, default=6)
    a = ap.parse_args()
    threads = torch.get_num_threads()
    one = _steps(a.backbone, a.batch, a.size, a.steps, threads)
    ctx = multiprocessing.get_context("spawn")
    with ctx.Pool(threads) as pool:
        each = pool.starmap(_steps, [(a.backbone, a.batch, a.size, a.steps, 1)] * threads)
    rel = sum(1.0 / s for s in each) / (1.0 / one)
    print(
        json_text(
            {
                "threads": threads,
                "one_process_s_per_step": round(one, 3),
                "processes": threads,
                "per_process_s_per_step": [round(s, 3) for s in each],
                "throughput_processes_over_one": round(rel, 2),
            }
        )
    )


if __name__ == "__main__":
    main()
