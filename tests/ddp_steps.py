"""A few NeMo training steps on a tiny dataset, in one process or under torchrun (tests/test_ddp.py).

    python tests/ddp_steps.py DATA OUT.pt B [B ...]                                  # one process
    python -m torch.distributed.run --standalone --nproc-per-node 2 tests/ddp_steps.py DATA OUT.pt B ...

For each global batch size B: a fresh model (seed 0), plain gradient descent and, under torchrun,
the data-parallel backbone (nvsm.parallel), then :data:`STEPS` steps of :func:`nvsm.train.train_pass` over
the first ``STEPS * B`` training images (shuffled and flipped from fixed seeds). Every rank writes
``OUT.pt.rankR`` (in one process ``OUT.pt.rank0``): per B, the model's state dict, the parameters'
change and the pass's statistics. ``--break`` names a part of the data-parallel step to break (the test's check that
it would notice): ``bank`` (no sum over the ranks in the vertex bank's average), ``weights``
(each rank's loss unweighted), ``bn`` (batch norm on each rank's shard).
"""

from __future__ import annotations

import argparse
import contextlib
import sys

import torch

from nvsm import dist, memory, parallel, train
from nvsm.data.format import Dataset
from nvsm.data.images import PoseImages
from nvsm.model import PoseModel

STEPS = 2
"""Steps per batch size: the second one uses the first one's vertex and clutter banks."""
LR = 0.5
"""The learning rate of the steps (SGD)."""


def tiny_config(data: str, batch_size: int) -> train.TrainConfig:
    """The tiny model of tests/test_train.py (16 channels, 300 vertices), with the ImageNet trunk."""
    return train.TrainConfig(
        data=data,
        category="car",
        batch_size=batch_size,
        pretrained=True,  # ImageNet weights (offline): a random trunk's gradients differ by ~1% between thread counts
        dim=16,
        n_vertices=300,
        clutter_size=64,
        bg_per_image=4,
    )


def run_steps(data: str, batch_size: int) -> dict:
    """:data:`STEPS` training steps with global batch ``batch_size``; the model's state and the statistics."""
    cfg = tiny_config(data, batch_size)
    ds = Dataset(data)
    split = ds.split("car", "train")
    torch.manual_seed(0)
    mcfg = train.model_config_for(cfg, ds, split)
    model = PoseModel(mcfg, pretrained=cfg.pretrained)
    _, scaler = train.build_optimizer(model, cfg)  # the device, the frozen stages
    # plain gradient descent: the parameters move by the gradient (Adam's first step, lr * sign(g), would
    # turn float rounding in gradients near 0 into differences of 2 lr)
    opt = torch.optim.SGD([p for p in model.parameters() if p.requires_grad], lr=LR)
    net = parallel.data_parallel(model, "cpu")
    start = {k: p.detach().clone() for k, p in model.named_parameters() if p.requires_grad}
    images = PoseImages(split, split.records[: STEPS * batch_size], flip=True, seed=3)
    loader = torch.utils.data.DataLoader(
        images, batch_size=batch_size, shuffle=True, generator=torch.Generator().manual_seed(5)
    )
    gen = torch.Generator().manual_seed(7)
    stats = train.train_pass(model, loader, cfg, mcfg.focal / 3000.0, gen, opt, scaler, progress=False, net=net)
    state = {k: v.detach().clone() for k, v in model.state_dict().items()}
    return {"state": state, "update": {k: state[k] - v for k, v in start.items()}, "stats": stats}


@contextlib.contextmanager
def broken(part: str | None):
    """Break one part of the data-parallel step while the block runs (``None``: nothing)."""
    if part is None:
        yield
        return
    saved = []

    def patch(obj, name, value):
        saved.append((obj, name, getattr(obj, name)))
        setattr(obj, name, value)

    if part == "bank":  # the vertex bank averages this rank's shard only
        update = memory.VertexMemory.update
        patch(memory.VertexMemory, "update", lambda self, f, v, across_ranks=False: update(self, f, v, False))
    elif part == "weights":  # each rank back-propagates its own mean loss
        patch(train, "_share_weighted_loss", _unweighted)
    elif part == "bn":  # batch norm with this rank's statistics
        patch(parallel, "_global_norm", lambda bn, x: torch.nn.BatchNorm2d.forward(bn, x))
    else:
        raise ValueError(f"--break: unknown part {part!r}")
    try:
        yield
    finally:
        for obj, name, value in reversed(saved):
            setattr(obj, name, value)


def _unweighted(ce, rep, stats, n_visible, n_local, n_global, bg_weight):
    loss = ce if rep is None else ce + bg_weight * rep
    return loss, {**stats, "loss": float(loss.detach())}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data")
    ap.add_argument("out")
    ap.add_argument("batch_sizes", nargs="+", type=int)
    ap.add_argument("--break", dest="part", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    dist.init_from_env("cpu")
    try:
        with broken(args.part):
            res = {b: run_steps(args.data, b) for b in args.batch_sizes}
        torch.save({"world_size": dist.world_size(), "results": res}, f"{args.out}.rank{dist.rank()}")
    finally:
        dist.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
