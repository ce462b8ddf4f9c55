r"""The contrastive vertex loss (paper eqs. 4-5, as NeMo trains it).

For every vertex ``r`` visible in image ``i``, with ``f = F_i(P_i x_r)`` the unit feature sampled at its
projection, ``m_u`` the vertex bank (:class:`nvsm.memory.VertexMemory`) and ``c_j`` the clutter bank::

    L_c = -mean_{i, r visible} log  exp(f . m_r / T) /
            ( sum_{u = r or |p_u - p_r| > radius} exp(f . m_u / T) + w_c sum_j exp(f . c_j / T) )

i.e. a softmax cross-entropy that pulls ``f`` toward its own vertex's feature (eq. 4) and pushes it
from the features of other vertices (eq. 5) -- except the vertex's image-space neighbours within
``radius`` pixels, whose features are legitimately similar -- and from background features, whose
terms are down-weighted by ``w_c`` (NeMo: T = 0.07, radius 48 px at full crop scale, w_c = 5e-3).
A repulsion term ``bg_weight * mean(g . m_u)`` over background features ``g`` and all vertex features
pushes background away from the object (NeMo: 0.1). Gradients flow into ``f`` and ``g`` only.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from nvsm.checks import check_shape


def vertex_contrastive_loss(
    vertex_feats: torch.Tensor,
    visible: torch.Tensor,
    memory: torch.Tensor,
    uv: torch.Tensor,
    clutter: torch.Tensor | None = None,
    background: torch.Tensor | None = None,
    temperature: float = 0.07,
    radius: float = 48.0,
    clutter_weight: float = 5e-3,
    bg_weight: float = 0.1,
) -> tuple[torch.Tensor, dict[str, float]]:
    """The contrastive loss of the module docstring.

    Args:
        vertex_feats: ``(B, V, D)`` unit features sampled at the vertex projections.
        visible: ``(B, V)`` bool, which vertices count.
        memory: ``(V, D)`` vertex bank (treated as constant).
        uv: ``(B, V, 2)`` vertex projections in crop pixels (for the neighbour exclusion).
        clutter: ``(K, D)`` clutter bank features, or ``None``.
        background: ``(B, N, D)`` background features of this batch for the repulsion term, or ``None``.
        temperature: ``T``.
        radius: neighbour-exclusion radius in crop pixels (scale it with the crop).
        clutter_weight: ``w_c``.
        bg_weight: weight of the repulsion term.

    Returns:
        ``(loss, stats)`` with ``stats`` holding the two terms and the fraction of visible vertices
        whose own bank feature is the most similar one (a training accuracy).

    Raises:
        ValueError: shape mismatches, or no visible vertex in the batch.
    """
    ce, rep, stats = vertex_contrastive_terms(
        vertex_feats, visible, memory, uv, clutter, background, temperature, radius, clutter_weight, bg_weight
    )
    loss = ce if rep is None else ce + bg_weight * rep
    return loss, stats


def vertex_contrastive_terms(
    vertex_feats: torch.Tensor,
    visible: torch.Tensor,
    memory: torch.Tensor,
    uv: torch.Tensor,
    clutter: torch.Tensor | None = None,
    background: torch.Tensor | None = None,
    temperature: float = 0.07,
    radius: float = 48.0,
    clutter_weight: float = 5e-3,
    bg_weight: float = 0.1,
) -> tuple[torch.Tensor, torch.Tensor | None, dict[str, float]]:
    """The two terms of :func:`vertex_contrastive_loss` (``loss = ce + bg_weight * rep``), apart:
    each is a mean over its own count, which a data-parallel step needs to weight each rank's share
    (``ce`` over the visible vertices ``visible.sum()``, ``rep`` over the ``B N V`` products).

    Args:
        as :func:`vertex_contrastive_loss`.

    Returns:
        ``(ce, rep, stats)``: ``ce`` the contrastive cross-entropy (a scalar), ``rep`` the mean
        background-to-vertex cosine (a scalar; ``None`` without background or with
        ``bg_weight = 0``), ``stats`` as :func:`vertex_contrastive_loss`'s.

    Raises:
        ValueError: shape mismatches, or no visible vertex in the batch.
    """
    dims = check_shape(vertex_feats, ["B", "V", "D"], "vertex_feats")
    b, v, d = dims["B"], dims["V"], dims["D"]
    check_shape(visible, [b, v], "visible")
    check_shape(memory, [v, d], "memory")
    check_shape(uv, [b, v, 2], "uv")
    if not visible.any():
        raise ValueError("visible: no visible vertex in the batch")
    memory = memory.detach().to(vertex_feats.dtype)
    bi, vi = torch.nonzero(visible, as_tuple=True)  # the P visible (image, vertex) rows
    f = vertex_feats[bi, vi]  # (P, D)
    logits = f @ memory.T / temperature  # (P, V)
    with torch.no_grad():  # (P, V): the vertices within `radius` of each positive in its image
        uvf = uv.to(vertex_feats.dtype)
        near = (torch.cdist(uvf, uvf) <= radius)[bi, vi]
    near[torch.arange(vi.numel(), device=near.device), vi] = False  # keep the positive
    logits = logits.masked_fill(near, float("-inf"))
    parts = [logits]
    if clutter is not None and clutter.shape[0] > 0:
        check_shape(clutter, ["K", d], "clutter")
        parts.append(f @ clutter.detach().to(vertex_feats.dtype).T / temperature + math.log(clutter_weight))
    full = torch.cat(parts, dim=-1)
    ce = F.cross_entropy(full, vi)
    rep = None
    stats = {"contrastive": float(ce.detach())}
    if background is not None and background.numel() > 0 and bg_weight > 0:
        check_shape(background, [b, "N", d], "background")
        rep = (background @ memory.T).mean()
        stats["background"] = float(rep.detach())
    with torch.no_grad():
        stats["vertex_accuracy"] = float((logits.argmax(-1) == vi).float().mean())
    return ce, rep, stats
