r"""Spatial matching (paper eq. 3): the similarity of a synthesized view ``R`` and an unlabelled map
``F`` is the mean cosine similarity over cells,

    S(R, F) = 1 / |C| * sum_{(h, w) in C} <R(h, w) / |R(h, w)|, F(h, w)>

where ``C`` is the set of cells the synthesized object covers (``region="object"``, the default:
measured: averaging over the whole map lets the background dominate; docs/method.md) or all
``H W`` cells (``region="full"``, the paper's literal eq. 3; uncovered cells count as 0)."""

from __future__ import annotations

import torch

from nvsm.checks import check_shape
from nvsm.geometry import Camera
from nvsm.nvsm.config import REGIONS
from nvsm.nvsm.synthesis import SynthViews, synthesize_views


@torch.no_grad()
def match_scores(views: SynthViews, fmaps: torch.Tensor, region: str = "object", chunk: int = 128) -> torch.Tensor:
    """Mean cosine similarity of every synthesized view with every feature map (paper eq. 3).

    Args:
        views: ``S`` synthesized views on an ``(h, w)`` grid with ``C`` channels (their device is
            where the scores are computed).
        fmaps: ``(M, C, h, w)`` unit feature maps, on any device (moved to the views' device
            ``chunk`` maps at a time, so a large pool may wait on the CPU).
        region: ``"object"`` (mean over the cells the view covers) or ``"full"`` (mean over all
            ``h w`` cells, uncovered cells counting 0).

    Returns:
        ``(S, M)`` float32 scores in [-1, 1] on the views' device; a view that covers no cell scores ``-inf``.

    Raises:
        ValueError: unknown region, or the maps' grid/channels differ from the views'.
    """
    if region not in REGIONS:
        raise ValueError(f"region: must be one of {REGIONS}, got {region!r}")
    s, h, w, c = views.features.shape
    check_shape(fmaps, ["M", c, h, w], "fmaps")
    r = views.features.reshape(s, h * w * c)
    denom = (
        views.n_cells.float().clamp_min(1) if region == "object" else torch.full((s,), float(h * w), device=r.device)
    )
    out = []
    for m in range(0, fmaps.shape[0], chunk):
        f = fmaps[m : m + chunk].to(r.device).float().permute(0, 2, 3, 1).reshape(-1, h * w * c)
        out.append(r @ f.T)
    scores = torch.cat(out, 1) / denom[:, None]
    return torch.where((views.n_cells > 0)[:, None], scores, torch.full_like(scores, float("-inf")))


@torch.no_grad()
def score_poses(
    vertices: torch.Tensor,
    faces: torch.Tensor,
    sigma: torch.Tensor,
    poses: torch.Tensor,
    grid_camera: Camera,
    fmaps: torch.Tensor,
    region: str = "object",
    chunk: int = 96,
    backend: str = "auto",
) -> torch.Tensor:
    """:func:`~nvsm.nvsm.synthesis.synthesize_views` then :func:`match_scores`, ``chunk`` views at a
    time (so thousands of views never sit in memory at once). Runs on the device of ``vertices``
    (``faces``, ``sigma`` and ``poses`` alike; ``fmaps`` anywhere). Returns ``(S, M)`` scores on that device."""
    out = []
    for s in range(0, poses.shape[0], chunk):
        views = synthesize_views(
            vertices, faces, sigma, poses[s : s + chunk], grid_camera, backend=backend, chunk=chunk
        )
        out.append(match_scores(views, fmaps, region=region))
    return torch.cat(out)
