"""Data-parallel training under ``torchrun``: the backbone in :class:`DistributedDataParallel`, with
batch norm over the global batch.

Each rank computes the training step on its contiguous shard of the global batch
(:func:`nvsm.dist.shard`). Two things would differ from one process training on the whole batch:

* the gradient: DDP averages the ranks' gradients, so each rank weights its loss by its share of
  the batch (:func:`nvsm.train.train_step` does that);
* batch norm's statistics, which in training mode are the batch's mean and variance:
  :func:`global_batch_norm` makes every training-mode BatchNorm of the backbone normalise with the
  mean and variance of the global batch (sums over the ranks, differentiable, as
  :class:`torch.nn.SyncBatchNorm` does on GPUs only) and update its running statistics with them.

In one process nothing changes: :func:`data_parallel` returns ``None`` and the converted layers run
BatchNorm's own code.
"""

from __future__ import annotations

import inspect
import logging

import torch
from torch.nn.modules.batchnorm import _BatchNorm
from torch.nn.parallel import DistributedDataParallel

from nvsm import dist

log = logging.getLogger(__name__)

__all__ = ["GlobalBatchNorm", "data_parallel", "global_batch_norm"]


class GlobalBatchNorm:
    """Mixin over a 2-D BatchNorm class (torch's ``BatchNorm2d``, timm's ``BatchNormAct2d``): in
    training mode under a process group, normalise ``(B, C, H, W)`` inputs with the mean and (biased)
    variance of every rank's batch together, and update the running statistics (unbiased variance)
    as one process with the whole batch would. Anything else runs the base class's ``forward``.

    A layer's ``drop`` and ``act`` (timm's ``BatchNormAct2d``) are applied after the normalisation,
    as the base class does. Parameters and buffers are the base class's: state dicts are unchanged.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not (self.training and dist.is_distributed()):
            return super().forward(x)  # type: ignore[misc]
        y = _global_norm(self, x)
        for name in ("drop", "act"):  # timm's BatchNormAct2d: the norm, then dropout and activation
            layer = getattr(self, name, None)
            if layer is not None:
                y = layer(y)
        return y


def _global_norm(bn: _BatchNorm, x: torch.Tensor) -> torch.Tensor:
    """``(B, C, H, W)`` -> ``(B, C, H, W)``: batch norm with the statistics of the global batch.

    The per-channel sums are shifted by the running mean (the same on every rank) against
    cancellation, summed over the ranks with :func:`nvsm.dist.all_reduce_sum_autograd` (so the
    gradient through the mean and variance reaches every rank), and combined into the biased
    variance that batch norm normalises with.
    """
    if x.dim() != 4:
        raise ValueError(f"{type(bn).__name__}: expected (B, C, H, W) input, got shape {tuple(x.shape)}")
    c = x.shape[1]
    xf = x.float()
    shift = bn.running_mean.detach().float() if bn.running_mean is not None else xf.new_zeros(c)  # (C,)
    xc = xf - shift.view(1, c, 1, 1)
    count = xf.new_tensor([x.numel() // c])
    tot = dist.all_reduce_sum_autograd(torch.cat([xc.sum((0, 2, 3)), (xc * xc).sum((0, 2, 3)), count]))
    n = tot[-1].detach()
    if float(n) < 2:
        raise ValueError(f"{type(bn).__name__}: batch norm needs more than one value per channel over the ranks")
    mc = tot[:c] / n
    var = (tot[c : 2 * c] / n - mc * mc).clamp_min(0.0)
    mean = shift + mc
    y = (xf - mean.view(1, c, 1, 1)) * torch.rsqrt(var + bn.eps).view(1, c, 1, 1)
    if bn.affine:
        y = y * bn.weight.view(1, c, 1, 1) + bn.bias.view(1, c, 1, 1)
    if bn.track_running_stats and bn.running_mean is not None and bn.running_var is not None:
        with torch.no_grad():
            factor = 0.0 if bn.momentum is None else bn.momentum
            if bn.num_batches_tracked is not None:
                bn.num_batches_tracked.add_(1)
                if bn.momentum is None:  # cumulative moving average, as torch's BatchNorm
                    factor = 1.0 / float(bn.num_batches_tracked)
            bn.running_mean.mul_(1 - factor).add_(mean.detach().to(bn.running_mean.dtype), alpha=factor)
            unbiased = var.detach() * (n / (n - 1))
            bn.running_var.mul_(1 - factor).add_(unbiased.to(bn.running_var.dtype), alpha=factor)
    return y.to(x.dtype)


_NO_FORWARD_BUFFER_SYNC = (
    {"forward_sync_buffers": False}
    if "forward_sync_buffers" in inspect.signature(DistributedDataParallel.__init__).parameters
    else {"broadcast_buffers": False}  # torch before forward_sync_buffers
)
"""DDP's option for "copy the buffers once at construction, not at every forward"."""

_VARIANTS: dict[type, type] = {}


def _global_variant(cls: type) -> type:
    """The :class:`GlobalBatchNorm` subclass of the BatchNorm class ``cls`` (made once)."""
    if issubclass(cls, GlobalBatchNorm):
        return cls
    if cls not in _VARIANTS:
        _VARIANTS[cls] = type(f"Global{cls.__name__}", (GlobalBatchNorm, cls), {"__module__": __name__})
    return _VARIANTS[cls]


def global_batch_norm(module: torch.nn.Module) -> int:
    """Make every 2-D BatchNorm layer in ``module`` a :class:`GlobalBatchNorm` (in place: each
    layer's class becomes its global variant, its parameters, buffers and state-dict keys stay).
    Returns the number of layers converted.

    Raises:
        ValueError: a 1-D or 3-D BatchNorm (only ``(B, C, H, W)`` layers are handled).
    """
    n = 0
    for m in module.modules():
        if isinstance(m, _BatchNorm) and not isinstance(m, GlobalBatchNorm):
            if not isinstance(m, torch.nn.BatchNorm2d):
                raise ValueError(f"global_batch_norm: {type(m).__name__} is not a 2-D BatchNorm")
            m.__class__ = _global_variant(type(m))
            n += 1
    return n


def data_parallel(model: torch.nn.Module, device: torch.device | str) -> DistributedDataParallel | None:
    """The backbone of ``model`` (a :class:`nvsm.model.PoseModel`) wrapped in
    :class:`DistributedDataParallel`, its BatchNorms global (:func:`global_batch_norm`); ``None`` in
    one process. Call it after :func:`nvsm.train.build_optimizer` (which freezes the early stages:
    DDP only reduces parameters that train) and pass it to :func:`nvsm.train.train_pass`.

    Buffers are not broadcast at every forward (``forward_sync_buffers=False``): the banks and the
    batch-norm statistics are kept equal on every rank by the training step itself; DDP's
    construction copies rank 0's parameters and buffers to every rank once.
    """
    if not dist.is_distributed():
        return None
    dev = torch.device(device)
    n = global_batch_norm(model.backbone)
    log.debug("data-parallel backbone: %d batch-norm layers over the global batch", n)
    ids = [dev.index if dev.index is not None else torch.cuda.current_device()] if dev.type == "cuda" else None
    return DistributedDataParallel(model.backbone, device_ids=ids, **_NO_FORWARD_BUFFER_SYNC)
