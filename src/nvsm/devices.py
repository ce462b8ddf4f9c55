"""Where the work runs, and in which precision.

Every computation of a pose model runs on the model's device (:attr:`nvsm.model.PoseModel.device`,
CPU or CUDA). Mixed precision is used in one place only, where it is safe: the backbone's forward
pass on CUDA (``float16`` autocast, :func:`feature_autocast`; training has its own, with a gradient
scaler, :func:`nvsm.train.build_optimizer`). The unit feature maps it returns are cast to
``float32`` before any use; the contrastive loss, the vertex and clutter banks, the render-and-compare
scoring and the Adam refinement (:mod:`nvsm.pose`) and NVSM's matching always run in ``float32``
(or ``float64`` for geometry). On the CPU nothing changes precision.
"""

from __future__ import annotations

import contextlib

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
