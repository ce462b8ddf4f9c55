"""CPU thread settings for small-tensor work (render-and-compare's scoring and refinement).

The render-and-compare loop (:class:`nvsm.pose.PoseEstimator`) runs hundreds of small PyTorch
operations per image (a few hundred covered cells of a 16x42 feature grid per pose). On the CPU,
splitting such operations over several intra-op threads only adds synchronisation: each operation
waits for every thread at its end, and on a machine shared with other work one descheduled thread
stalls all of them (OpenMP's waiting threads also spin, burning the CPU time the others need).
Measured with ``benchmarks/predict_speed.py`` on the project's 2-core VM: with torch's default of
2 threads, one photo took several seconds of wall time and ten times the CPU time of one thread.

:func:`cpu_threads` runs a block with a given number of intra-op threads and restores the previous
setting afterwards (:func:`threads_of_config`: the same around a method, the count from the object's
settings); the backbone (large convolutions, where threads do help) keeps the caller's
setting. ``torch.set_num_threads`` is not scoped to the block by torch: with torch's OpenMP build it
sets the calling thread's count and the count that threads started meanwhile begin with (threads
already running keep theirs). The library changes the count only here, so a library call
(``nvsm.load_run``, ``LoadedRun.predict``, ``nvsm.evaluate``, a request to ``nvsm serve``) leaves
the caller's count as it was; only the workers of ``nvsm bench`` (processes of their own) set theirs.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import TypeVar

import torch

F = TypeVar("F", bound=Callable)


@contextmanager
def cpu_threads(n: int | None, device: torch.device | str | None = None) -> Iterator[None]:
    """Run the block with at most ``n`` torch intra-op threads when ``device`` is the CPU.

    Args:
        n: the thread count (``None`` or ``0``: leave torch's setting alone); never raises the
            current count, only lowers it.
        device: where the block computes (``None``: the CPU); on another device nothing changes.

    Raises:
        ValueError: a negative ``n``.
    """
    if n is not None and n < 0:
        raise ValueError(f"threads: a non-negative count, got {n}")
    dev = torch.device("cpu") if device is None else torch.device(device)
    before = torch.get_num_threads()
    if not n or dev.type != "cpu" or n >= before:
        yield
        return
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def threads_of_config(method: F) -> F:
    """Decorate a method of an object with ``cfg.threads`` and ``device`` (such as
    :class:`nvsm.pose.PoseEstimator`) to run it under :func:`cpu_threads` with them."""

    @functools.wraps(method)
    def wrapper(self, *args, **kwargs):
        with cpu_threads(self.cfg.threads, self.device):
            return method(self, *args, **kwargs)

    return wrapper  # type: ignore[return-value]
