"""Data-parallel process groups (``torchrun``) and the few collectives nvsm needs.

Every function works in a single process too (no process group: world size 1, rank 0, the
collectives return their input), so library code calls them unconditionally.

``torchrun --nproc-per-node N -m nvsm train ...`` sets ``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK`` and
``MASTER_ADDR``/``MASTER_PORT``; :func:`init_from_env` starts the process group from them: gloo on
the CPU, NCCL on CUDA (one process per GPU, ``cuda:LOCAL_RANK``).

Conventions: ranks own contiguous shards (:func:`shard`), so gathering shards in rank order gives
back the single-process order.
"""

from __future__ import annotations

import gc
import logging
import os
from collections.abc import Sequence
from typing import Any

import torch
import torch.distributed as td

log = logging.getLogger(__name__)

__all__ = [
    "all_gather_cat",
    "all_gather_objects",
    "all_reduce_sum",
    "all_reduce_sum_autograd",
    "barrier",
    "broadcast_object",
    "comm_device",
    "env_rank",
    "env_world_size",
    "init_from_env",
    "is_distributed",
    "is_main",
    "rank",
    "rank_seed",
    "require_one_process",
    "shard",
    "shutdown",
    "world_size",
]


def env_world_size() -> int:
    """``WORLD_SIZE`` from the environment (1 when not launched by torchrun)."""
    try:
        return max(1, int(os.environ.get("WORLD_SIZE", "1")))
    except ValueError as e:
        raise ValueError(f"WORLD_SIZE: expected an integer, got {os.environ.get('WORLD_SIZE')!r}") from e


def env_rank() -> int:
    """``RANK`` from the environment (0 when not launched by torchrun); known before the process
    group starts (e.g. to quieten the logging of the other ranks)."""
    try:
        return max(0, int(os.environ.get("RANK", "0")))
    except ValueError as e:
        raise ValueError(f"RANK: expected an integer, got {os.environ.get('RANK')!r}") from e


def require_one_process(what: str) -> None:
    """Refuse to run ``what`` under torchrun with more than one process.

    Raises:
        RuntimeError: ``WORLD_SIZE`` > 1, naming ``what`` and the fix.
    """
    n = env_world_size()
    if n > 1:
        raise RuntimeError(
            f"{what} runs in one process; launch it without torchrun (WORLD_SIZE is {n}; "
            "only `nvsm train --method nemo|nvsm` trains data-parallel)"
        )


def is_distributed() -> bool:
    """Whether a process group with more than one process is running."""
    return td.is_available() and td.is_initialized() and td.get_world_size() > 1


def rank() -> int:
    """This process's rank (0 without a process group)."""
    return td.get_rank() if td.is_available() and td.is_initialized() else 0


def world_size() -> int:
    """Number of processes (1 without a process group)."""
    return td.get_world_size() if td.is_available() and td.is_initialized() else 1


def is_main() -> bool:
    """Rank 0: the one process that writes checkpoints, logs and reports."""
    return rank() == 0


def init_from_env(device: str = "cpu") -> torch.device:
    """Start the process group torchrun describes in the environment; returns this rank's device.

    Args:
        device: ``"cpu"`` (gloo) or ``"cuda"``/``"cuda:K"`` (NCCL; each rank takes ``cuda:LOCAL_RANK``).

    Returns:
        The device this rank computes on; ``torch.device(device)`` when not launched by torchrun.

    Raises:
        RuntimeError: CUDA asked for but fewer GPUs visible than local ranks.
    """
    dev = torch.device(device)
    if env_world_size() == 1 or is_distributed():
        return dev if not is_distributed() or dev.type != "cuda" else torch.device("cuda", torch.cuda.current_device())
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if dev.type == "cuda":
        if local >= torch.cuda.device_count():
            raise RuntimeError(
                f"--device cuda: local rank {local} has no GPU ({torch.cuda.device_count()} visible); "
                "use --nproc-per-node no larger than the number of GPUs"
            )
        torch.cuda.set_device(local)
        dev = torch.device("cuda", local)
        td.init_process_group("nccl", device_id=dev)
    else:
        td.init_process_group("gloo")
    log.info("process group: rank %d of %d (%s)", rank(), world_size(), td.get_backend())
    return dev


def shutdown() -> None:
    """Destroy the process group, if any, with the garbage collected before and after.

    Without the collections a rank sometimes died at exit with SIGABRT ("terminate called without
    an active exception") after finishing its work: about 1 run in 4 of the two-rank E-step test
    with refinement (tests/test_ddp_nvsm.py), none of 100 with a collection. What a reference cycle
    still holds is otherwise freed during the interpreter's finalization, with the group's last
    references.
    """
    if td.is_available() and td.is_initialized():
        gc.collect()
        td.destroy_process_group()
        gc.collect()


def barrier() -> None:
    """Wait for every rank (no-op in one process)."""
    if is_distributed():
        td.barrier()


def rank_seed(seed: int, r: int | None = None) -> int:
    """The seed of rank ``r`` (this rank by default) derived from the run's ``seed``: rank 0 keeps
    ``seed``, so a one-process run is unchanged."""
    r = rank() if r is None else r
    return int(seed) + 7919 * int(r)


def shard(n: int, r: int | None = None, world: int | None = None) -> range:
    """Contiguous share of ``range(n)`` owned by rank ``r`` of ``world``: sizes differ by at most one,
    the first ``n % world`` ranks take one more; shards in rank order concatenate to ``range(n)``."""
    r = rank() if r is None else r
    world = world_size() if world is None else world
    if not 0 <= r < world:
        raise ValueError(f"rank {r} outside a world of {world}")
    base, extra = divmod(n, world)
    start = r * base + min(r, extra)
    return range(start, start + base + (1 if r < extra else 0))


def comm_device(t: torch.Tensor) -> torch.device:
    """Where the process group's backend can move ``t``: this rank's GPU under NCCL (which takes
    CUDA tensors only), the CPU under gloo for a CPU tensor, else ``t``'s own device."""
    if is_distributed() and td.get_backend() == "nccl" and t.device.type != "cuda":
        return torch.device("cuda", torch.cuda.current_device())
    return t.device


def all_reduce_sum(t: torch.Tensor) -> torch.Tensor:
    """Sum ``t`` over the ranks, in place; returns ``t`` (on its own device: a CPU tensor goes
    through the GPU under NCCL and comes back)."""
    if is_distributed():
        dev = comm_device(t)
        if dev == t.device:
            td.all_reduce(t, op=td.ReduceOp.SUM)
        else:
            c = t.to(dev)
            td.all_reduce(c, op=td.ReduceOp.SUM)
            t.copy_(c)
    return t


class _SumOverRanks(torch.autograd.Function):
    """Sum over the ranks whose backward sums the gradients over the ranks too (each rank's output
    is the same sum, so the gradient of every rank's loss flows back to every rank's input)."""

    @staticmethod
    def forward(ctx, t: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        out = t.clone(memory_format=torch.contiguous_format)
        td.all_reduce(out, op=td.ReduceOp.SUM)
        return out

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        g = grad.clone(memory_format=torch.contiguous_format)
        td.all_reduce(g, op=td.ReduceOp.SUM)
        return g


def all_reduce_sum_autograd(t: torch.Tensor) -> torch.Tensor:
    """Sum ``t`` over the ranks, differentiably (a new tensor; ``t`` itself in one process).

    The backward pass sums the incoming gradients over the ranks: with every rank's loss ``L_r``
    depending on the sum, rank ``r``'s input receives the gradient of ``sum_r L_r``. Every rank
    must call it in the same order (it is a collective, forward and backward)."""
    if not is_distributed():
        return t
    return _SumOverRanks.apply(t)


def all_gather_cat(t: torch.Tensor, dim: int = 0) -> torch.Tensor:
    """Concatenate every rank's ``t`` along ``dim`` in rank order; sizes along ``dim`` may differ
    between ranks (the other dimensions must agree). The result is on ``t``'s device."""
    if not is_distributed():
        return t
    home, dev = t.device, comm_device(t)
    t = t.to(dev)
    sizes = [torch.zeros((), dtype=torch.long, device=t.device) for _ in range(world_size())]
    td.all_gather(sizes, torch.tensor(t.shape[dim], device=t.device))
    sizes_i = [int(s) for s in sizes]
    most = max(sizes_i)
    pad_shape = list(t.shape)
    pad_shape[dim] = most - t.shape[dim]
    padded = torch.cat([t, t.new_zeros(pad_shape)], dim=dim) if pad_shape[dim] else t.contiguous()
    out = [torch.empty_like(padded) for _ in sizes_i]
    td.all_gather(out, padded)
    return torch.cat([o.narrow(dim, 0, s) for o, s in zip(out, sizes_i)], dim=dim).to(home)


def all_gather_objects(obj: Any) -> list[Any]:
    """Every rank's picklable ``obj``, in rank order (``[obj]`` in one process)."""
    if not is_distributed():
        return [obj]
    out: list[Any] = [None] * world_size()
    td.all_gather_object(out, obj)
    return out


def broadcast_object(obj: Any, src: int = 0) -> Any:
    """Rank ``src``'s picklable ``obj`` on every rank."""
    if not is_distributed():
        return obj
    box: Sequence[Any] = [obj]
    td.broadcast_object_list(box, src=src)  # type: ignore[arg-type]
    return box[0]
