"""Where the work runs, and in which precision.

Every computation of a pose model runs on the model's device (:attr:`nvsm.model.PoseModel.device`,
CPU or CUDA). Mixed precision is used in one place only, where it is safe: the backbone's forward
pass on CUDA (``float16`` autocast, :func:`feature_autocast`; training has its own, with a gradient
scaler, :func:`nvsm.train.build_optimizer`). The unit feature maps it returns are cast to
``float32`` before any use; the contrastive loss, the vertex and clutter banks, the render-and-compare
scoring and the Adam refinement (:mod:`nvsm.pose`) and NVSM's matching always run in ``float32``
(or ``float64`` for geometry). On the CPU nothing changes precision.

Also here: :func:`check_device` (whether this machine has a device) and :func:`peak_rss_mb` (the
process's peak memory, recorded by training and evaluation).
"""

from __future__ import annotations

import contextlib
import resource

import torch


def feature_autocast(device: torch.device | str, enabled: bool = True) -> contextlib.AbstractContextManager:
    """A context for the backbone's forward pass: ``torch.autocast("cuda", torch.float16)`` when
    ``enabled`` and ``device`` is a CUDA device, otherwise one that changes nothing (the CPU, MPS).

    Callers cast what the backbone returns to ``float32`` (``.float()``) before using it.
    """
    dev = torch.device(device)
    if enabled and dev.type == "cuda":
        return torch.autocast(device_type="cuda", dtype=torch.float16)
    return contextlib.nullcontext()


def check_device(name: str, what: str = "device") -> torch.device:
    """The :class:`torch.device` ``name``, if this machine has it.

    Raises:
        ValueError: not a device name, or CUDA/MPS asked for where there is none (naming ``what``).
    """
    try:
        dev = torch.device(name)
    except (RuntimeError, TypeError) as exc:
        raise ValueError(f"{what}: {name!r} is not a device (cpu, cuda, cuda:0, ...): {exc}") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(
                f"{what}: {name!r} asked for, but CUDA is not available on this machine "
                f"(torch {torch.__version__}); use --device cpu"
            )
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ValueError(
                f"{what}: {name!r} asked for, but this machine has {torch.cuda.device_count()} CUDA device(s)"
            )
    if dev.type == "mps" and not torch.backends.mps.is_available():
        raise ValueError(f"{what}: {name!r} asked for, but MPS is not available on this machine; use --device cpu")
    return dev


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far, in MiB (Linux ``ru_maxrss``)."""
    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1)
