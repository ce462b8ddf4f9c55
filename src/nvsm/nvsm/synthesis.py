"""Neural view synthesis (paper eq. 2) and the round schedule: rotate the cuboid to ``theta +
delta`` (azimuth offsets ``delta`` at fixed steps, 10 degrees by default, within the current
half-range ``R``; elevation and in-plane rotation are the anchor's, plus optional elevation offsets)
and rasterise the vertex features into stride-8 feature maps. Round ``r``'s half-range is
``start_range + r * range_step`` until the anchors' ranges cover every azimuth
(:func:`coverage_range_deg`), then 180 degrees (:func:`range_schedule`)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch

from nvsm.checks import check_shape
from nvsm.geometry import Camera, make_poses
from nvsm.render import render_features

if TYPE_CHECKING:
    from nvsm.nvsm.config import NVSMConfig


def azimuth_offsets(half_range_deg: float, step_deg: float = 10.0) -> torch.Tensor:
    """Offsets ``delta`` (radians) in ``[-R, R]`` at ``step`` spacing; the whole circle (``360 / step``
    offsets, no duplicate at +-180) once ``R >= 180``."""
    if step_deg <= 0:
        raise ValueError(f"step_deg: must be positive, got {step_deg}")
    if half_range_deg < 0:
        raise ValueError(f"half_range_deg: must be >= 0, got {half_range_deg}")
    if half_range_deg >= 180.0:
        n = int(round(360.0 / step_deg))
        return torch.arange(n, dtype=torch.float64) * math.radians(360.0 / n) - math.pi
    k = int(math.floor(half_range_deg / step_deg + 1e-9))
    return torch.arange(-k, k + 1, dtype=torch.float64) * math.radians(step_deg)


def synthesis_poses(
    anchor_poses: torch.Tensor,
    half_range_deg: float,
    step_deg: float = 10.0,
    elevation_offsets_deg: Sequence[float] = (0.0,),
    distance: float = 5.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The poses of one round's synthesized views.

    Args:
        anchor_poses: ``(A, 4)`` labelled poses.
        half_range_deg: current half-range ``R`` of azimuth offsets.
        step_deg: spacing of the offsets (the paper: 10 degrees).
        elevation_offsets_deg: elevation offsets added to each anchor's elevation (clamped to
            [-89, 89] degrees).
        distance: the distance of the synthesized views (normalised crops: 5).

    Returns:
        ``(poses (S, 4) float32, anchor (S,) long)``: each synthesized pose and the anchor it came from.
    """
    check_shape(anchor_poses, ["A", 4], "anchor_poses")
    d = azimuth_offsets(half_range_deg, step_deg)
    de = torch.tensor([math.radians(x) for x in elevation_offsets_deg], dtype=torch.float64)
    a_idx, e_idx, d_idx = torch.meshgrid(
        torch.arange(anchor_poses.shape[0]), torch.arange(de.numel()), torch.arange(d.numel()), indexing="ij"
    )
    a_idx, e_idx, d_idx = a_idx.reshape(-1), e_idx.reshape(-1), d_idx.reshape(-1)
    p = anchor_poses.double()[a_idx]
    az = torch.remainder(p[:, 0] + d[d_idx], 2 * math.pi)
    el = (p[:, 1] + de[e_idx]).clamp(math.radians(-89), math.radians(89))
    return make_poses(az, el, p[:, 2], distance, dtype=torch.float32), a_idx


def grid_poses(
    step_deg: float = 10.0, elevations_deg: Sequence[float] = (0.0, 10.0, 20.0, 30.0), distance: float = 5.0
) -> torch.Tensor:
    """``(360 / step * E, 4)`` views on a fixed grid: azimuths ``0, step, ...`` (radians) x the
    elevations, in-plane rotation 0, at ``distance`` (144 views for the
    defaults). Used instead of anchor-centred views when those would be too many (many anchors)."""
    az = azimuth_offsets(180.0, step_deg) + math.pi
    el = torch.tensor([math.radians(x) for x in elevations_deg], dtype=torch.float64)
    a, e = torch.meshgrid(az, el, indexing="ij")
    zero = torch.zeros(a.numel(), dtype=torch.float64)
    return make_poses(a.reshape(-1), e.reshape(-1), zero, distance, dtype=torch.float32)


def round_views(anchor_poses: torch.Tensor, half_range_deg: float, ncfg: NVSMConfig) -> tuple[torch.Tensor, bool]:
    """One round's synthesized poses: the anchor-centred views of :func:`synthesis_poses`, or the
    grid of :func:`grid_poses` when the range is the whole circle and the anchor views would number
    more than ``ncfg.max_views``. Returns ``(poses (S, 4), grid used)``."""
    n_offsets = azimuth_offsets(half_range_deg, ncfg.sample_step_deg).numel()
    n = anchor_poses.shape[0] * len(ncfg.elevation_offsets_deg) * n_offsets
    if half_range_deg >= 180.0 and n > ncfg.max_views:
        return grid_poses(ncfg.sample_step_deg, ncfg.grid_elevations_deg), True
    return synthesis_poses(anchor_poses, half_range_deg, ncfg.sample_step_deg, ncfg.elevation_offsets_deg)[0], False


def coverage_range_deg(anchor_azimuths: torch.Tensor) -> float:
    """The smallest half-range ``R`` (degrees) for which the anchors' azimuth ranges ``[a - R, a + R]``
    cover the whole circle: half the largest gap between neighbouring anchor azimuths."""
    a = torch.sort(torch.remainder(anchor_azimuths.double(), 2 * math.pi)).values
    gaps = torch.diff(torch.cat([a, a[:1] + 2 * math.pi]))
    return math.degrees(float(gaps.max())) / 2.0


def range_schedule(cfg: NVSMConfig, cover_deg: float) -> list[float]:
    """The half-range of every round: ``start + r * step`` until it reaches ``cover_deg``, then 180
    (every azimuth from every anchor view: the whole pose space)."""
    ranges: list[float] = []
    r = cfg.start_range_deg
    n = cfg.rounds
    while True:
        ranges.append(180.0 if r >= cover_deg else r)
        if n is not None and len(ranges) >= n:
            break
        if n is None and ranges[-1] >= 180.0:
            ranges += [180.0] * cfg.extra_rounds
            break
        r += cfg.range_step_deg
    return ranges


@dataclass
class SynthViews:
    """Synthesized feature maps: ``features (S, h, w, C)`` unit per covered cell (zero elsewhere),
    ``mask (S, h, w)`` bool (the cells the object covers with a non-zero feature), ``poses (S, 4)``."""

    features: torch.Tensor
    mask: torch.Tensor
    poses: torch.Tensor

    @property
    def n_cells(self) -> torch.Tensor:
        """``(S,)`` covered cells per view."""
        return self.mask.flatten(1).sum(1)


@torch.no_grad()
def synthesize_views(
    vertices: torch.Tensor,
    faces: torch.Tensor,
    sigma: torch.Tensor,
    poses: torch.Tensor,
    grid_camera: Camera,
    backend: str = "auto",
    chunk: int = 64,
) -> SynthViews:
    """Rasterise the cuboid with vertex features ``sigma (V, C)`` at ``poses (S, 4)`` on the feature
    grid (paper eq. 2). Rendered features are renormalised per cell; cells whose interpolated
    feature is (near) zero, i.e. drawn only from unseen vertices, are left out of the mask."""
    check_shape(sigma, [vertices.shape[0], "C"], "sigma")
    check_shape(poses, ["S", 4], "poses")
    feats, masks = [], []
    for s in range(0, poses.shape[0], chunk):
        out = render_features(vertices, faces, sigma.float(), poses[s : s + chunk], grid_camera, backend=backend)
        norm = out.features.norm(dim=-1)
        m = out.mask & (norm > 1e-4)
        feats.append(
            torch.where(m[..., None], out.features / norm.clamp_min(1e-4)[..., None], torch.zeros_like(out.features))
        )
        masks.append(m)
    return SynthViews(torch.cat(feats), torch.cat(masks), poses)
