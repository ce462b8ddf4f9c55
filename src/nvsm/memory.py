"""The mesh's vertex feature bank (Sigma) and the clutter (background) bank.

* :class:`VertexMemory` holds one unit feature per cuboid vertex, updated by a moving average of the
  features sampled at the vertex's projections in the images where it is visible (paper eq. 8,
  NeMo's memory bank). Unlike NeMo's code, the batch average divides by the number of images in which
  each vertex is visible (not by the batch size), and vertices unseen in a batch are left untouched.
* :class:`ClutterBank` is a ring buffer of background features sampled away from the object; its
  normalised mean is the clutter model of render-and-compare (NeMo's single clutter vector). Unlike
  NeMo's queue, no slot keeps its random initialisation: only written slots are used.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from nvsm import dist
from nvsm.checks import check_shape


class VertexMemory(torch.nn.Module):
    """Per-vertex features ``(V, D)``, unit norm, with a moving-average update.

    Args:
        n_vertices: ``V``.
        dim: ``D``.
        momentum: weight of the old value in each update (NeMo: 0.9; the paper's ``1 - alpha``).
        seed: seeds the random unit initialisation.
    """

    def __init__(self, n_vertices: int, dim: int, momentum: float = 0.9, seed: int = 0):
        super().__init__()
        if not 0.0 <= momentum < 1.0:
            raise ValueError(f"momentum: must lie in [0, 1), got {momentum}")
        g = torch.Generator().manual_seed(seed)
        self.register_buffer("features", F.normalize(torch.randn(n_vertices, dim, generator=g), dim=1))
        self.register_buffer("count", torch.zeros(n_vertices, dtype=torch.long))
        self.momentum = float(momentum)

    @property
    def n_vertices(self) -> int:
        return int(self.features.shape[0])

    @property
    def dim(self) -> int:
        return int(self.features.shape[1])

    @torch.no_grad()
    def batch_mean(
        self, feats: torch.Tensor, visible: torch.Tensor, across_ranks: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean feature of each vertex over the images where it is visible.

        Args:
            feats: ``(B, V, D)`` features sampled at the vertices' projections.
            visible: ``(B, V)`` bool.
            across_ranks: each rank passes its shard of a global batch: the per-vertex sums and
                counts are summed over the ranks (:func:`nvsm.dist.all_reduce_sum`), so every rank
                gets the mean over the whole batch (no effect in one process).

        Returns:
            ``(mean (V, D) unit-normalised, n (V,) number of images)``; rows with ``n = 0`` are zero.
        """
        b = check_shape(feats, ["B", self.n_vertices, self.dim], "feats")["B"]
        check_shape(visible, [b, self.n_vertices], "visible")
        w = visible.to(feats.dtype)[..., None]
        s = (feats * w).sum(0)
        n = visible.sum(0)
        if across_ranks:
            s, n = dist.all_reduce_sum(s), dist.all_reduce_sum(n)
        return F.normalize(s, dim=1), n

    @torch.no_grad()
    def update(self, feats: torch.Tensor, visible: torch.Tensor, across_ranks: bool = False) -> None:
        """Moving-average update: ``m_v <- normalize(momentum m_v + (1 - momentum) mean_v)`` for every
        vertex visible in the batch; a vertex's first update sets it to the mean. ``feats (B, V, D)``,
        ``visible (B, V)``; with ``across_ranks`` the batch is every rank's shard together
        (:meth:`batch_mean`), and every rank makes the same update."""
        mean, n = self.batch_mean(feats.to(self.features.dtype), visible, across_ranks)
        seen = n > 0
        first = seen & (self.count == 0)
        later = seen & (self.count > 0)
        new = self.features.clone()
        new[first] = mean[first]
        new[later] = F.normalize(self.momentum * self.features[later] + (1 - self.momentum) * mean[later], dim=1)
        self.features.copy_(new)
        self.count += n.to(self.count.dtype)

    @torch.no_grad()
    def set_mean(self, feats: torch.Tensor, visible: torch.Tensor) -> None:
        """Set every seen vertex to its mean over the given images (NVSM eq. 7: mesh features from the
        labelled anchors); unseen vertices are set to zero (no evidence) and their count to 0."""
        mean, n = self.batch_mean(feats.to(self.features.dtype), visible)
        self.features.copy_(torch.where((n > 0)[:, None], mean, torch.zeros_like(mean)))
        self.count.copy_(n.to(self.count.dtype))


class ClutterBank(torch.nn.Module):
    """A ring buffer of ``size`` background features ``(D,)``.

    Args:
        size: capacity (NeMo: 2560).
        dim: ``D``.
    """

    def __init__(self, size: int = 2560, dim: int = 128):
        super().__init__()
        if size < 1:
            raise ValueError(f"size: must be positive, got {size}")
        self.register_buffer("bank", torch.zeros(size, dim))
        self.register_buffer("ptr", torch.zeros((), dtype=torch.long))
        self.register_buffer("filled", torch.zeros((), dtype=torch.long))

    @torch.no_grad()
    def push(self, feats: torch.Tensor) -> None:
        """Add ``(N, D)`` features, overwriting the oldest once full."""
        check_shape(feats, ["N", self.bank.shape[1]], "feats")
        feats = F.normalize(feats.to(self.bank.dtype), dim=1)
        size = self.bank.shape[0]
        if feats.shape[0] >= size:
            self.bank.copy_(feats[-size:])
            self.ptr.zero_()
            self.filled.fill_(size)
            return
        idx = (self.ptr + torch.arange(feats.shape[0], device=self.bank.device)) % size
        self.bank[idx] = feats
        self.ptr.copy_((self.ptr + feats.shape[0]) % size)
        self.filled.copy_(torch.clamp(self.filled + feats.shape[0], max=size))

    def features(self) -> torch.Tensor:
        """``(n, D)`` the written features (``n <= size``)."""
        return self.bank[: int(self.filled)] if int(self.filled) < self.bank.shape[0] else self.bank

    def mean(self) -> torch.Tensor:
        """The clutter model: the normalised mean of the written features, ``(D,)``.

        Raises:
            RuntimeError: the bank is empty.
        """
        f = self.features()
        if f.shape[0] == 0:
            raise RuntimeError("clutter bank is empty: push background features first")
        return F.normalize(f.mean(0), dim=0)


def sample_features(fmap: torch.Tensor, uv: torch.Tensor, stride: int) -> torch.Tensor:
    """Bilinear samples of a feature map at image points, renormalised to unit length.

    Args:
        fmap: ``(B, D, h, w)`` stride-``stride`` feature maps.
        uv: ``(B, N, 2)`` image pixel coordinates ``(u, v)`` (see :mod:`nvsm.geometry`); points
            outside the map take the nearest border value.
        stride: the map's stride.

    Returns:
        ``(B, N, D)`` unit features (differentiable w.r.t. ``fmap``).
    """
    b, d, h, w = fmap.shape
    check_shape(uv, [b, "N", 2], "uv")
    g = torch.stack([2.0 * uv[..., 0] / (stride * w) - 1.0, 2.0 * uv[..., 1] / (stride * h) - 1.0], dim=-1)
    out = F.grid_sample(
        fmap, g[:, :, None, :].to(fmap.dtype), mode="bilinear", padding_mode="border", align_corners=False
    )
    return F.normalize(out[..., 0].transpose(1, 2), dim=-1)
