r"""NVSM: neural view synthesis and matching, pseudo-labels, and the EM-type training (paper 3.1-3.3).

The three steps of one pseudo-labelling pass, each a small function:

1. **Mesh features from the anchors** (:func:`anchor_mesh_features`, paper eqs. 1 and 7): project
   the cuboid's vertices with each labelled image's pose, keep the visible ones (z-buffer), sample
   the image's unit feature map there and average over the anchors. A vertex that no anchor sees
   gets a zero feature (no evidence) and is never drawn.
2. **Neural view synthesis** (:func:`synthesis_poses`, :func:`synthesize_views`, eq. 2): rotate the
   cuboid to ``theta + delta`` (azimuth offsets ``delta`` at fixed steps, 10 degrees by default,
   within the current half-range ``R``; elevation and in-plane rotation are the anchor's, plus
   optional elevation offsets) and rasterise the vertex features into stride-8 feature maps.
3. **Spatial matching and pseudo-labels** (:func:`match_scores`, :func:`select_pseudo_labels`,
   eq. 3): the similarity of a synthesized view ``R`` and an unlabelled map ``F`` is the mean cosine
   similarity over cells,

       S(R, F) = 1 / |C| * sum_{(h, w) in C} <R(h, w) / |R(h, w)|, F(h, w)>

   where ``C`` is the set of cells the synthesized object covers (``region="object"``, the default:
   measured: averaging over the whole map lets the background dominate; docs/method.md) or
   all ``H W`` cells (``region="full"``, the paper's literal eq. 3; uncovered cells count as 0).
   Every unlabelled image is assigned the synthesized pose it matches best; for each pose the
   ``per_pose`` best of its images whose (calibrated) score reaches ``tau`` become pseudo-labelled
   with that pose, so an image claimed by several poses goes to the one it matches best.

**Calibrated threshold.** Raw cosine levels depend on the feature extractor (ImageNet trunk
features of 152 channels score around 0.4, trained 128-d ones above 0.9), so ``tau`` is applied to
each image's best score divided by a reference: the ``reference_quantile`` (0.95) quantile of the
pool's best scores in that round. ``tau = 0.9`` thus reads "at least 90% of the score that the
best-matching 5% of the unlabelled images reach". (A first design divided by the labelled images'
leave-one-out scores at their true poses; with 7 labels spread over the pose space those
references were far below the pool's scores, and ``tau`` selected nearly everything.) If fewer than
``min_pseudo`` images pass, ``tau`` is lowered by ``tau_decrement`` down to ``tau_min``; a round in
which nothing passes even then trains on the labelled images only and says so in the log.

**EM-type training** (:func:`train_nvsm`, section 3.3): round ``r`` pseudo-labels the unlabelled
pool with half-range ``R_r = start_range + r * range_step`` until the anchors' ranges cover every
azimuth (:func:`coverage_range_deg`), from then on with every azimuth around every anchor view
(180 degrees: the whole pose space; :func:`range_schedule`), then trains the feature extractor with NeMo's
contrastive loss (eqs. 4-5, :mod:`nvsm.losses`) on the
labelled plus the pseudo-labelled images (each round re-labels the whole pool with the improved
features), updating the vertex features by moving average (eq. 8).
The unlabelled pool is the rest of the training split, or another dataset's split
(``unlabelled``, e.g. real photos; :func:`unlabelled_pool`) whose labels, if any, are never used.
The first round matches with the backbone's ImageNet trunk features
(:meth:`nvsm.backbones.FeatureExtractor.pretrained_features`) and mesh features from the anchors;
later rounds use the trained features and the learned vertex bank. After the last round, pose is
estimated by render-and-compare with the learned mesh features (:mod:`nvsm.pose`), exactly as for
NeMo, so ``nvsm eval`` and ``nvsm predict`` work on NVSM runs unchanged.

Anchors are mirrored by default (``flip_anchors``): a left-right mirrored labelled image is a
labelled image of the mirrored pose ``(2 pi - a, e, -theta)`` (the categories are symmetric), which
doubles the labelled views at no cost (NVSM's public script has the same idea, disabled).

**Over several processes** (``torchrun --nproc-per-node N -m nvsm train --method nvsm``; section 3b,
docs/distributed.md): each rank extracts and sums eq. 7's features over its contiguous share of the
anchors (sums and counts all-reduced), extracts its share of the unlabelled pool and scores every
synthesized view against it (the ``(S, M)`` scores gathered in rank order), refines the pseudo-labels
of its share (gathered in order), so every rank selects and holds one process's pseudo-labels; the
warm-up and the rounds train through the data-parallel step of :mod:`nvsm.train` on the same global
batches; rank 0 alone writes the run folder. In one process every collective returns its input.
"""

from __future__ import annotations

import functools
import logging
import math
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from nvsm import dist
from nvsm.backbones import PRETRAINED_STRIDES, check_strides
from nvsm.checks import check_shape
from nvsm.configs.nvsm import REGIONS, NVSMConfig
from nvsm.data.format import Annotation, Dataset, Split
from nvsm.data.images import PoseImages, cache_key
from nvsm.data.splits import select_records
from nvsm.devices import feature_autocast
from nvsm.geometry import (
    Camera,
    flip_poses,
    flip_principal,
    make_poses,
    pose_error,
    pose_to_rotation,
    project_points,
    rotation_error,
)
from nvsm.io import json_default, json_text, write_text
from nvsm.memory import sample_features
from nvsm.mesh import CuboidMesh, vertex_visibility
from nvsm.metrics import viewpoint_bin, viewpoint_index
from nvsm.model import ModelConfig, PoseModel
from nvsm.parallel import data_parallel
from nvsm.pool_select import mirror_consistent, select_balanced, subset
from nvsm.pose import PoseConfig, PoseEstimator
from nvsm.pseudo import PseudoLabels, calibrate, pseudo_record, select_pseudo_labels
from nvsm.render import rasterize, render_features
from nvsm.run import RunDir, seed_everything
from nvsm.settings import defaults_of
from nvsm.train import (
    build_optimizer,
    check_crops,
    check_device,
    extract,
    model_config_for,
    parallel_info,
    peak_rss_mb,
    train_pass,
)
from nvsm.viz import save_figure

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------------------------
# 1. mesh features from anchors
# --------------------------------------------------------------------------------------------


@torch.no_grad()
def anchor_mesh_features(
    fmaps: torch.Tensor,
    poses: torch.Tensor,
    principal: torch.Tensor,
    mesh: CuboidMesh,
    crop_camera: Camera,
    stride: int = 8,
    backend: str = "auto",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mesh features from labelled images (paper eqs. 1 and 7).

    Args:
        fmaps: ``(A, C, h, w)`` unit feature maps of the anchors (stride ``stride``).
        poses: ``(A, 4)`` their poses (radians, :mod:`nvsm.geometry` convention).
        principal: ``(A, 2)`` their principal points in crop pixels.
        mesh: the cuboid.
        crop_camera: the crop camera (its principal point is replaced by ``principal``).

    Returns:
        ``(sigma (V, C), seen (V,) long)``: the unit mean feature of each vertex over the anchors
        where it is visible (zero rows where no anchor sees it) and the number of those anchors.
    """
    return mesh_features_from_sums(
        *anchor_feature_sums(fmaps, poses, principal, mesh, crop_camera, stride=stride, backend=backend)
    )


@torch.no_grad()
def anchor_feature_sums(
    fmaps: torch.Tensor,
    poses: torch.Tensor,
    principal: torch.Tensor,
    mesh: CuboidMesh,
    crop_camera: Camera,
    stride: int = 8,
    backend: str = "auto",
) -> tuple[torch.Tensor, torch.Tensor]:
    """The sums behind eq. 7: ``(s (V, C) float32, n (V,) long)``, the sum of each vertex's unit
    features over the anchors where it is visible and the number of those anchors (arguments as
    :func:`anchor_mesh_features`). Sums over disjoint sets of anchors add up (ranks of a
    data-parallel run each sum their share; :func:`mesh_features_from_sums` normalises the total)."""
    a = check_shape(fmaps, ["A", "C", "h", "w"], "fmaps")["A"]
    check_shape(poses, [a, 4], "poses")
    check_shape(principal, [a, 2], "principal")
    cam = Camera(crop_camera.focal, crop_camera.image_size, principal.double())
    uv, _ = project_points(mesh.vertices, poses.double(), cam)
    vis = vertex_visibility(mesh, poses.double(), cam, backend=backend)
    f = sample_features(fmaps.float(), uv.float(), stride)  # (A, V, C)
    w = vis.float()[..., None]
    return (f * w).sum(0), vis.sum(0)


def mesh_features_from_sums(s: torch.Tensor, n: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. 7 from :func:`anchor_feature_sums`' ``s (V, C)`` and ``n (V,)``: ``(sigma (V, C), n)``,
    the unit mean where ``n > 0`` and zero rows elsewhere."""
    check_shape(n, [s.shape[0]], "n")
    return torch.where((n > 0)[:, None], F.normalize(s, dim=1), torch.zeros_like(s)), n


# --------------------------------------------------------------------------------------------
# 2. neural view synthesis
# --------------------------------------------------------------------------------------------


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


# --------------------------------------------------------------------------------------------
# 3. spatial matching and pseudo-labels
# --------------------------------------------------------------------------------------------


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
    """:func:`synthesize_views` then :func:`match_scores`, ``chunk`` views at a time (so thousands of
    views never sit in memory at once). Runs on the device of ``vertices`` (``faces``, ``sigma`` and
    ``poses`` alike; ``fmaps`` anywhere). Returns ``(S, M)`` scores on that device."""
    out = []
    for s in range(0, poses.shape[0], chunk):
        views = synthesize_views(
            vertices, faces, sigma, poses[s : s + chunk], grid_camera, backend=backend, chunk=chunk
        )
        out.append(match_scores(views, fmaps, region=region))
    return torch.cat(out)


# --------------------------------------------------------------------------------------------
# 3b. the same steps over the ranks of a data-parallel run (torchrun; nvsm.dist)
# --------------------------------------------------------------------------------------------


def rank_subset(data: torch.utils.data.Dataset, share: range) -> torch.utils.data.Dataset:
    """The items ``share`` of ``data`` (``data`` itself when the share is all of it: one process)."""
    if share == range(len(data)):  # type: ignore[arg-type]
        return data
    return torch.utils.data.Subset(data, list(share))


@torch.no_grad()
def anchor_mesh_features_ranks(
    features,
    data: torch.utils.data.Dataset,
    poses: torch.Tensor,
    principal: torch.Tensor,
    mesh: CuboidMesh,
    crop_camera: Camera,
    stride: int = 8,
    flip: bool = False,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. 7 over the ranks: each rank extracts the features of its contiguous share
    (:func:`nvsm.dist.shard`) of the ``A`` anchors (and of their mirrored copies with ``flip``),
    sums them (:func:`anchor_feature_sums`), and the sums and counts are summed over the ranks
    (:func:`nvsm.dist.all_reduce_sum`), so every rank holds the same mesh features. In one process
    this is :func:`anchor_mesh_features` on all the anchors, bit for bit.

    Args:
        features: ``features(dataset, flip) -> (N, C, h, w)`` unit feature maps of a dataset's images.
        data: the ``A`` anchors' images.
        poses: ``(A', 4)`` the labelled views (:func:`anchor_views` order: the anchors, then with
            ``flip`` their mirrored copies, ``A' = 2 A``).
        principal: ``(A', 2)`` their principal points.
        flip: whether ``poses`` holds the mirrored copies.

    Returns:
        ``(sigma (V, C), seen (V,) long)`` as :func:`anchor_mesh_features`.
    """
    a = len(data)  # type: ignore[arg-type]
    check_shape(poses, [2 * a if flip else a, 4], "poses")
    share = dist.shard(a)
    views = list(share) + ([a + i for i in share] if flip else [])
    sums: tuple[torch.Tensor, torch.Tensor] | None = None
    if views:
        sub = rank_subset(data, share)
        fa = features(sub, False)
        if flip:
            fa = torch.cat([fa, features(sub, True)])
        sums = anchor_feature_sums(fa, poses[views], principal[views], mesh, crop_camera, stride)
    if dist.is_distributed():
        shapes = [x for x in dist.all_gather_objects(None if sums is None else tuple(sums[0].shape)) if x]
        s, n = sums or (torch.zeros(shapes[0]), torch.zeros(shapes[0][0], dtype=torch.long))
        sums = dist.all_reduce_sum(s), dist.all_reduce_sum(n)
    if sums is None:
        raise ValueError("anchor_mesh_features_ranks: no anchors")
    return mesh_features_from_sums(*sums)


@torch.no_grad()
def pool_match_scores(
    vertices: torch.Tensor,
    faces: torch.Tensor,
    sigma: torch.Tensor,
    poses: torch.Tensor,
    grid_camera: Camera,
    fmaps: torch.Tensor,
    n_pool: int,
    region: str = "object",
) -> torch.Tensor:
    """Eq. 3 over the ranks: :func:`score_poses` of the ``S`` views against this rank's contiguous
    share ``fmaps (M_r, C, h, w)`` of the unlabelled pool (:func:`nvsm.dist.shard` of ``n_pool``; an
    empty share may be ``(0,)``), gathered along the pool axis in rank order, so every rank holds
    the ``(S, n_pool)`` scores of one process (column for column the same computation).

    Raises:
        ValueError: the shares do not add up to ``n_pool``.
    """
    share = dist.shard(n_pool)
    if fmaps.shape[0] != len(share):
        raise ValueError(f"fmaps: this rank's share of the pool has {len(share)} images, got {fmaps.shape[0]} maps")
    if len(share):
        local = score_poses(vertices, faces, sigma, poses, grid_camera, fmaps, region=region)
    else:
        local = torch.zeros(poses.shape[0], 0, device=vertices.device)
    scores = dist.all_gather_cat(local, dim=1)
    check_shape(scores, [poses.shape[0], n_pool], "gathered scores")
    return scores


def refine_owned(index: torch.Tensor, poses: torch.Tensor, fmaps: torch.Tensor, n_pool: int, refine) -> torch.Tensor:
    """Refine pseudo-labels over the ranks: each rank refines those whose pool image lies in its
    share (:func:`nvsm.dist.shard` of ``n_pool``, whose feature maps ``fmaps (M_r, C, h, w)`` it
    holds), and the refined poses are gathered in rank order, which is the order of ``index``
    (sorted) since the shares are contiguous.

    Args:
        index: ``(N,)`` sorted pool indices of the pseudo-labels (the same on every rank).
        poses: ``(N, 4)`` their poses.
        fmaps: this rank's share of the pool's feature maps.
        refine: ``refine(poses (K, 4), fmaps (K, C, h, w)) -> (K, 4)``.

    Returns:
        ``(N, 4)`` refined poses, the same on every rank.

    Raises:
        ValueError: ``index`` unsorted or outside ``[0, n_pool)``, or ``poses`` not ``(N, 4)``.
    """
    n = check_shape(index, ["N"], "index")["N"]
    check_shape(poses, [n, 4], "poses")
    if n and (int(index.min()) < 0 or int(index.max()) >= n_pool or bool((index.diff() < 0).any())):
        raise ValueError(f"index: pseudo-labels' pool indices must be sorted and lie in [0, {n_pool})")
    share = dist.shard(n_pool)
    mine = (index >= share.start) & (index < share.stop)
    local = poses[mine]
    if local.shape[0]:
        local = refine(local, fmaps[index[mine] - share.start])
    out = dist.all_gather_cat(local)
    check_shape(out, [index.shape[0], 4], "gathered poses")
    return out


# --------------------------------------------------------------------------------------------
# 4. the EM-type training
# --------------------------------------------------------------------------------------------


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


def pseudo_coarse_diagnostic(pool: Sequence[Annotation], pl: PseudoLabels) -> dict[str, Any]:
    """For pseudo-labelled pool records with a coarse viewpoint: how many (``pseudo_coarse_n``) and
    the share whose pseudo-label azimuth falls in the labelled 8-bin viewpoint
    (``pseudo_coarse_acc_diagnostic``, :mod:`nvsm.metrics`). A diagnostic for the log only: it is
    computed after the selection and never feeds it. ``{}`` when no pool record has a viewpoint."""
    if not any(r.label == "viewpoint" for r in pool):
        return {}
    idx = [k for k, i in enumerate(pl.index.tolist()) if pool[i].label == "viewpoint"]
    if not idx:
        return {"pseudo_coarse_n": 0, "pseudo_coarse_acc_diagnostic": None}
    bins = viewpoint_bin(pl.poses[idx, 0].double().numpy())
    want = np.array([viewpoint_index(pool[int(pl.index[k])].viewpoint) for k in idx])
    return {"pseudo_coarse_n": len(idx), "pseudo_coarse_acc_diagnostic": float((bins == want).mean())}


def _readable(
    split: Split, records: Sequence[Annotation], cache: dict[tuple[str, str], np.ndarray]
) -> tuple[list[Annotation], list[str]]:
    """Decode every record's crop into ``cache``; return the readable records and a message per
    unreadable one."""
    ok, bad = [], []
    for r in records:
        if cache_key(split, r) in cache:
            ok.append(r)
            continue
        try:
            cache[cache_key(split, r)] = np.array(split.load_image(r), dtype=np.uint8)
            ok.append(r)
        except Exception as exc:  # DatasetError, truncated files, ...
            bad.append(f"{r.id}: {exc}")
    return ok, bad


def anchor_views(anchors: Sequence[Annotation], flip: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """``(poses (A', 4), principal (A', 2))`` of the labelled views, float64: the anchors' own, then
    (with ``flip``) their mirrored copies (:func:`nvsm.geometry.flip_poses`), ``A' = 2 A``."""
    poses = torch.tensor([r.pose for r in anchors], dtype=torch.float64)
    principal = torch.tensor([r.principal for r in anchors], dtype=torch.float64)
    if flip:
        w = torch.tensor([float(r.width) for r in anchors], dtype=torch.float64)
        poses = torch.cat([poses, flip_poses(poses)])
        principal = torch.cat([principal, flip_principal(principal, w)])
    return poses, principal


def _max_spread_deg(poses: torch.Tensor) -> float:
    if poses.shape[0] < 2:
        return 0.0
    rot = pose_to_rotation(poses.double())
    return math.degrees(float(rotation_error(rot[:, None], rot[None, :]).max()))


def plot_em(rows: Sequence[dict[str, Any]], path: str | Path, title: str = "") -> Path:
    """The EM plot: pseudo-labelled images per round (bars) and, where ground truth exists, their
    accuracy within pi/6 and median error (lines)."""
    import matplotlib  # imported on use: about a second of start-up that only plots need

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    r = [row["round"] for row in rows]
    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    ax.bar(r, [row["n_pseudo"] for row in rows], color="#9ecae1", label="pseudo-labelled images")
    ax.set_xlabel("EM round (synthesis half-range in degrees)")
    ax.set_xticks(r, [f"{row['round']}\n({row['range_deg']:.0f})" for row in rows])
    ax.set_ylabel("pseudo-labelled images")
    if rows and rows[0].get("pool"):
        ax.set_ylim(0, rows[0]["pool"])
    ax2 = ax.twinx()
    if any(row.get("pseudo_acc_pi_6") is not None for row in rows):
        acc = [100 * row["pseudo_acc_pi_6"] if row.get("pseudo_acc_pi_6") is not None else float("nan") for row in rows]
        med = [
            row.get("pseudo_median_error_deg") if row.get("pseudo_median_error_deg") is not None else float("nan")
            for row in rows
        ]
        ax2.plot(r, acc, "o-", color="#d62728", label="accuracy within pi/6 (%)")
        ax2.plot(r, med, "s--", color="#555555", label="median error (deg)")
        ax2.axhline(80, color="#d62728", lw=0.6, ls=":")
        ax2.set_ylim(0, 100)
        ax2.set_ylabel("% / degrees")
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, loc="lower right", fontsize=8)
    ax.set_title(title or "NVSM pseudo-labels per EM round", fontsize=10)
    return save_figure(fig, path)


def _refine(
    poses: torch.Tensor,
    fmaps: torch.Tensor,
    sigma: torch.Tensor,
    clutter: torch.Tensor | None,
    vertices: torch.Tensor,
    faces: torch.Tensor,
    grid: Camera,
    steps: int,
) -> torch.Tensor:
    """Render-and-compare refinement of pseudo-labels (``(N, 4)`` from their synthesized poses), on
    the device of ``vertices`` (``fmaps (N, C, h, w)``, ``sigma`` and ``clutter`` anywhere); the
    refined poses are returned on ``poses``' device."""
    est = PoseEstimator(
        vertices,
        faces,
        sigma,
        clutter,
        grid,
        PoseConfig(steps=steps, azimuths=1, elevations_deg=(0.0,), thetas_deg=(0.0,)),
    )
    out = []
    for s in range(0, poses.shape[0], 32):
        p0 = poses[s : s + 32].to(est.device)
        p, _, failed = est.refine(fmaps[s : s + 32], p0, steps)
        bad = ~torch.isfinite(p).all(1) | failed  # keep the synthesized pose of any that went non-finite
        out.append(torch.where(bad[:, None], p0, p).to(poses.device))
    return torch.cat(out)


def warn_once(msg: str, *args: Any) -> None:
    """Log a warning about the run as a whole: on rank 0 (the other ranks of a data-parallel run
    compute the same and log it at debug level); in one process, :meth:`logging.Logger.warning`."""
    log.log(logging.WARNING if dist.is_main() else logging.DEBUG, msg, *args)


RESUME_FREE = ("rounds", "extra_rounds", "max_minutes", "device", "num_workers", "epochs")
"""Settings a resumed NVSM run may change (how many rounds and where it trains)."""


def train_nvsm(
    cfg,
    ncfg: NVSMConfig | None = None,
    out: str | Path = "runs/nvsm",
    progress: bool = True,
    unlabelled: str | Path | None = None,
    unlabelled_split: str = "train",
) -> Path:
    """Train NVSM (section 3.3) into the run folder ``out``; resumes from its last finished round.

    Args:
        cfg: a :class:`nvsm.train.TrainConfig` (data, category, ``shots`` labelled images, optimiser,
            batch size, seed, device). Without ``unlabelled`` the rest of the category's training split
            is the unlabelled pool: its ground truth is never used for training, only to report
            pseudo-label accuracy. ``shots=None`` makes every record of the training split an anchor
            (needs ``unlabelled``).
        ncfg: the :class:`NVSMConfig`.
        unlabelled: another dataset whose ``<category>/<unlabelled_split>`` is the unlabelled pool
            (e.g. real photos from ``nvsm data photos``; records of any label kind). Its crops must
            have the labelled data's size and focal. Pseudo-label accuracy is reported only for
            pool records with a pose; for records with a coarse viewpoint the log gives, as a
            diagnostic never used for selection, the share of pseudo-labels in the labelled bin
            (``pseudo_coarse_acc_diagnostic``). If it names the labelled split itself, the anchors
            are left out of the pool (as without it).
        out: the run folder: ``config.json``, ``checkpoint.pt`` (after every round), ``model.pt``,
            ``em_log.jsonl`` (one line per round), ``em.png`` and ``rounds/round_XX.json`` (every
            pseudo-label with its score, and its error where ground truth exists).

    One process at a time trains in a folder (:func:`nvsm.io.run_lock`); a finished run asked for no
    more rounds than it has is left as it is. Under ``torchrun`` (``WORLD_SIZE`` > 1) it trains
    data-parallel (module docstring): ``cfg.batch_size`` is the global batch, rank 0 alone holds and
    writes ``out`` (``config.json`` records ``parallel``: the world size and the ranks' seeds; each
    log row its ``processes``), and the run resumes under any number of processes.

    Raises:
        ValueError: no ``shots``, too few labelled images, unreadable labelled images, an empty
            pool, a run folder holding a run with another configuration, or (under ``torchrun``)
            fewer than one labelled image per process or a ``batch_size`` below the number of processes.
        nvsm.io.FolderInUseError: another process trains in ``out``.
        nvsm.io.CheckpointError: ``out/checkpoint.pt`` is damaged or unsafe.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out: {out} is a file, not a run folder; choose another path")
    if cfg.method != "nvsm":
        raise ValueError(f"method: train_nvsm() trains NVSM, but TrainConfig.method is {cfg.method!r}")
    check_device(cfg.device)
    dev = dist.init_from_env(cfg.device)
    with RunDir.open(out, "nvsm train", log_name="em_log.jsonl", unit="round") as run:
        path = _train_nvsm_in(run, cfg, ncfg or NVSMConfig(), progress, unlabelled, unlabelled_split, dev)
    dist.barrier()  # every rank returns once rank 0 has written the model
    return path


def unlabelled_pool(
    cfg, split: Split, anchors: Sequence[Annotation], unlabelled: str | Path | None, unlabelled_split: str = "train"
) -> tuple[Split, list[Annotation], dict[str, Any]]:
    """The unlabelled pool of an NVSM run: ``(its split, its records, its settings for config.json)``.

    Without ``unlabelled``: the training split less the anchors. With it: the records of
    ``<unlabelled>/<category>/<unlabelled_split>`` (less the anchors if that is the labelled split).

    Raises:
        ValueError: the pool dataset lacks the category or split, its record ids collide with the
            anchors', or the pool is empty.
        nvsm.data.format.DatasetError: the pool dataset cannot be read.
    """
    aid = {r.id for r in anchors}
    if unlabelled is None:
        return split, [r for r in split.records if r.id not in aid], {}
    uds = Dataset(unlabelled)
    if cfg.category not in uds.categories:
        raise ValueError(f"--unlabelled: {unlabelled} has no category {cfg.category!r} (it has {uds.categories})")
    if unlabelled_split not in uds.splits(cfg.category):
        raise ValueError(
            f"--unlabelled-split: {unlabelled} has no split {cfg.category}/{unlabelled_split!r} "
            f"(it has {uds.splits(cfg.category)})"
        )
    psplit = uds.split(cfg.category, unlabelled_split)
    if psplit.root.resolve() == split.root.resolve():
        recs = [r for r in psplit.records if r.id not in aid]
    else:
        clash = sorted(aid & {r.id for r in psplit.records})
        if clash:
            raise ValueError(
                f"--unlabelled: {len(clash)} record ids of {psplit.root} are also labelled ids of "
                f"{split.root} (e.g. {clash[0]}); give the pool unique ids"
            )
        recs = list(psplit.records)
    if not recs:
        raise ValueError(f"--unlabelled: {psplit.root} holds no unlabelled record")
    kinds = dict(sorted(Counter(r.label for r in recs).items()))
    log.info(
        "unlabelled pool: %d records of %s (%s)",
        len(recs),
        psplit.root,
        ", ".join(f"{k} {v}" for k, v in kinds.items()),
    )
    return psplit, recs, {"data": str(unlabelled), "split": unlabelled_split, "labels": kinds}


def _train_nvsm_in(
    run: RunDir,
    cfg,
    ncfg: NVSMConfig,
    progress: bool,
    unlabelled=None,
    unlabelled_split="train",
    dev: torch.device | None = None,
) -> Path:
    out = run.path
    world = dist.world_size()
    progress = progress and dist.is_main()  # one set of progress bars: rank 0's
    ds = Dataset(cfg.data)
    if cfg.category not in ds.categories:
        raise ValueError(f"category: {cfg.category!r} is not in {cfg.data} (it has {ds.categories})")
    if cfg.shots is None and unlabelled is None:
        raise ValueError(
            "NVSM needs --shots: the number of labelled images (the rest of the split is the "
            "unlabelled pool), or --shots all with an --unlabelled pool"
        )
    split = ds.split(cfg.category, "train", nonempty=True)
    if unlabelled is None and cfg.shots >= len(split.records):
        raise ValueError(
            f"shots: {cfg.shots} labelled images leave no unlabelled pool in {cfg.category}/train "
            f"({len(split.records)} images)"
        )
    anchors = select_records(split, cfg.shots, cfg.split_seed)
    cache: dict[tuple[str, str], np.ndarray] = {}
    anchors, bad_a = _readable(split, anchors, cache)
    if bad_a:
        raise ValueError(f"{len(bad_a)} labelled image(s) cannot be read, e.g. {bad_a[0]}; fix or remove them")
    if min(cfg.batch_size, len(anchors)) < world:  # a round may train on the labelled images alone
        raise ValueError(
            f"batch_size: NVSM over {world} processes needs global batches of at least {world} images, and a round "
            f"may train on the {len(anchors)} labelled image(s) alone (batch {min(cfg.batch_size, len(anchors))}): "
            "launch fewer processes (torchrun --nproc-per-node), label more images or raise --batch-size"
        )
    aid = {r.id for r in anchors}
    mcfg = model_config_for(cfg, ds, split)
    pool_split, pool, pool_settings = unlabelled_pool(cfg, split, anchors, unlabelled, unlabelled_split)
    check_crops(mcfg, pool_split, pool, "unlabelled pool")
    pool, bad = _readable(pool_split, pool, cache)
    if bad:
        warn_once(
            "%d unlabelled image(s) cannot be read and are left out (listed in %s), e.g. %s",
            len(bad),
            out / "unreadable.txt",
            bad[0],
        )
    if not pool:
        raise ValueError(f"{pool_split.root}: no readable unlabelled images")
    a_poses, a_principal = anchor_views(anchors, ncfg.flip_anchors)
    spread = _max_spread_deg(a_poses[: len(anchors)])
    cover = coverage_range_deg(a_poses[:, 0])
    ranges = range_schedule(ncfg, cover)
    if len(anchors) > 1 and spread < 20.0:
        warn_once(
            "the %d labelled poses are all alike (at most %.0f degrees apart): matching must reach %.0f degrees "
            "from them; "
            "the schedule has %d rounds (%s degrees). Label more varied poses if you can.",
            len(anchors),
            spread,
            cover,
            len(ranges),
            ranges,
        )
    if ranges[-1] < 180.0:
        warn_once(
            "with %d rounds the synthesis range reaches %.0f degrees only; %.0f are needed to cover the pose space",
            len(ranges),
            ranges[-1],
            cover,
        )

    resolved = {
        "train": asdict(cfg),
        "nvsm": asdict(ncfg),
        "anchors": sorted(aid),
        "n_labelled": len(anchors),
        "pool_size": len(pool),
        "unreadable": len(bad),
        "coverage_range_deg": cover,
        "ranges_deg": ranges,
        "unlabelled": pool_settings,  # {} : the rest of the training split
    }
    dev = torch.device(cfg.device) if dev is None else dev
    defaults = {"train": defaults_of(type(cfg)), "nvsm": defaults_of(NVSMConfig)}
    ck = run.resume(resolved, ("train", "nvsm", "unlabelled"), RESUME_FREE, len(ranges), dev, defaults)
    if run.finished:
        return out
    if run.writes:  # rank 0 alone writes in the run folder
        (out / "rounds").mkdir(parents=True, exist_ok=True)
        if bad:
            (out / "unreadable.txt").write_text("\n".join(bad) + "\n")
    if world > 1:  # this rank's device (cuda:LOCAL_RANK); the recorded settings keep the one asked for
        cfg = replace(cfg, device=str(dev))
    run.seed(cfg.seed)  # the same on every rank: the model's initialisation and every draw are global
    scale = mcfg.focal / 3000.0
    model = PoseModel(mcfg, pretrained=cfg.pretrained)
    opt, scaler = build_optimizer(model, cfg)
    start, secs_before = run.restore(ck, model, opt)  # the log is cut back to the checkpoint
    warmed = start > 0 or bool(ck is not None and ck.get("warmed_up", False))
    rows = run.read_log()
    net = data_parallel(model, dev)  # the data-parallel backbone under torchrun; None in one process
    run.write_config({**resolved, "model": mcfg.to_dict(), **({"parallel": parallel_info(cfg.seed)} if net else {})})

    pool_data = PoseImages(pool_split, pool, cache=cache, labelled=False)
    anchor_data = PoseImages(split, anchors, cache=cache)
    # ground truth of the pool, only to report (NaN where a record has none)
    gt = torch.tensor([r.pose if r.has_pose else [math.nan] * 4 for r in pool], dtype=torch.float64)
    has_gt = torch.tensor([r.has_pose for r in pool])

    t0 = time.perf_counter()
    verts, faces = model.vertices, model.faces  # on dev: matching and refinement run there
    if not warmed and ncfg.warmup_steps > 0:  # training on the labels alone (redone if a run stopped in it)
        data = PoseImages(split, list(anchors), flip=cfg.flip, seed=cfg.seed + 104729, cache=cache)
        gen = torch.Generator().manual_seed(cfg.seed + 104729)
        bs = min(cfg.batch_size, len(anchors)) if len(anchors) > 1 else 1
        sampler = torch.utils.data.RandomSampler(
            data, replacement=True, num_samples=ncfg.warmup_steps * bs, generator=gen
        )
        loader = torch.utils.data.DataLoader(
            data, batch_size=bs, sampler=sampler, num_workers=cfg.num_workers, drop_last=True
        )
        means = train_pass(
            model,
            loader,
            cfg,
            scale,
            gen,
            opt,
            scaler,
            f"warm-up: training on the {len(anchors)} labelled images",
            progress,
            net=net,
        )
        log.info(
            "warm-up: %d steps on the %d labelled images (loss %.3f, vertex accuracy %.2f)",
            ncfg.warmup_steps,
            len(anchors),
            means["loss"],
            means["vertex_accuracy"],
        )
        secs_before += time.perf_counter() - t0
        t0 = time.perf_counter()
        run.save_checkpoint(
            model, opt, 0, secs_before, warmed_up=True
        )  # a run stopped in round 1 resumes after the warm-up
    for rnd in range(start, len(ranges)):
        tr = time.perf_counter()
        model.eval()
        imagenet = rnd == 0 and ncfg.initial_features == "imagenet"
        fn = (lambda x: model.backbone.pretrained_features(x, ncfg.imagenet_strides)) if imagenet else model.features

        def feats(data, flip=False, desc="features", fn=fn):  # computed on dev, stored on the CPU (a whole pool)
            def run(x):
                with feature_autocast(dev, cfg.amp):
                    return fn(x.to(dev))

            return extract(run, data, flip=flip, batch_size=cfg.batch_size, progress=progress, desc=desc)

        if rnd == 0:  # eq. 7: mesh features from the labelled (and mirrored) images, each rank its share
            sigma, seen = anchor_mesh_features_ranks(
                lambda d, flip: feats(d, flip=flip),
                anchor_data,
                a_poses,
                a_principal,
                model.mesh,
                model.crop_camera(),
                model.stride,
                flip=ncfg.flip_anchors,
            )
        else:  # eq. 8: the vertex bank learned by moving average
            seen = model.memory.count
            sigma = torch.where((seen > 0)[:, None], model.memory.features, torch.zeros_like(model.memory.features))
        # eq. 3 over this rank's contiguous share of the pool, scores gathered: every rank holds all of them
        fp = feats(rank_subset(pool_data, dist.shard(len(pool))), desc=f"round {rnd + 1}: unlabelled features")
        syn, on_grid = round_views(a_poses, ranges[rnd], ncfg)
        if on_grid:
            log.info(
                "round %d: %d anchor views: matching against the %d-view grid", rnd + 1, a_poses.shape[0], syn.shape[0]
            )
        scores = pool_match_scores(
            verts, faces, sigma.to(dev), syn.to(dev), model.grid_camera().to(dev), fp, len(pool), region=ncfg.region
        )
        scores = scores.cpu()  # cpu: the selection below indexes the pool's records
        best = scores.max(0).values
        ref = calibrate(best, ncfg.reference_quantile)
        if not math.isfinite(ref) or ref <= 0:
            warn_once("round %d: match scores are not positive (reference %.3g); no pseudo-labels", rnd + 1, ref)
            pl = select_pseudo_labels(
                torch.full_like(scores, -1.0),
                syn,
                tau=ncfg.tau,
                per_pose=ncfg.per_pose,
                min_pseudo=ncfg.min_pseudo,
                tau_min=ncfg.tau_min,
                tau_decrement=ncfg.tau_decrement,
            )
        elif ncfg.balance_views > 0:
            pl = select_balanced(scores / ref, syn, ncfg.balance_views, ncfg.tau_min)
        else:
            pl = select_pseudo_labels(
                scores / ref,
                syn,
                tau=ncfg.tau,
                per_pose=ncfg.per_pose,
                min_pseudo=ncfg.min_pseudo,
                tau_min=ncfg.tau_min,
                tau_decrement=ncfg.tau_decrement,
            )
        if ncfg.refine_steps > 0 and len(pl):  # each rank refines the pseudo-labels of its share
            clutter = None if imagenet or int(model.clutter.filled) == 0 else model.clutter.mean()
            pl.poses = refine_owned(
                pl.index,
                pl.poses,
                fp,
                len(pool),
                functools.partial(
                    _refine,
                    sigma=sigma,
                    clutter=clutter,
                    vertices=verts,
                    faces=faces,
                    grid=model.grid_camera(),
                    steps=ncfg.refine_steps,
                ),
            )
        del fp
        if ncfg.mirror_tolerance_deg is not None and len(pl):  # the mirrored pool, matched against the same views
            fm = feats(rank_subset(pool_data, dist.shard(len(pool))), flip=True, desc=f"round {rnd + 1}: mirrored")
            ms = pool_match_scores(
                verts, faces, sigma.to(dev), syn.to(dev), model.grid_camera().to(dev), fm, len(pool), region=ncfg.region
            )
            n_before = len(pl)
            ms = ms.cpu()  # cpu: the mirror check indexes the pool's records
            pl = subset(pl, mirror_consistent(pl, ms, syn, ncfg.mirror_tolerance_deg))
            log.info("round %d: %d of %d pseudo-labels mirror-consistent", rnd + 1, len(pl), n_before)
            del fm
        if pl.lowered:
            warn_once(
                "round %d: fewer than %d images passed tau=%.2f; lowered it to %.2f",
                rnd + 1,
                ncfg.min_pseudo,
                ncfg.tau,
                pl.tau,
            )
        err = pose_error(pl.poses.double(), gt[pl.index]) if len(pl) else torch.zeros(0)  # NaN without ground truth
        all_err = pose_error(syn[scores.argmax(0)].double(), gt)
        known = has_gt[pl.index] if len(pl) else torch.zeros(0, dtype=torch.bool)
        row: dict[str, Any] = {
            "round": rnd + 1,
            "range_deg": ranges[rnd],
            "features": "imagenet" if imagenet else "trained",
            "warmup_steps": ncfg.warmup_steps if rnd == 0 else 0,
            "views": int(syn.shape[0]),
            "vertices_seen": int((seen > 0).sum()),
            "reference_score": ref,
            "tau": pl.tau,
            "tau_lowered": pl.lowered,
            "pool": len(pool),
            "n_pseudo": len(pl),
            "pseudo_acc_pi_6": float((err[known] < math.pi / 6).double().mean()) if known.any() else None,
            "pseudo_median_error_deg": math.degrees(float(err[known].median())) if known.any() else None,
            "best_match_acc_pi_6_all": float((all_err[has_gt] < math.pi / 6).double().mean()) if has_gt.any() else None,
            **pseudo_coarse_diagnostic(pool, pl),
        }
        pseudo = [
            pseudo_record(pool[i], pl.poses[k].tolist(), {"round": rnd + 1, "score": float(pl.score[k])})
            for k, i in enumerate(pl.index.tolist())
        ]
        if run.writes:
            (out / "rounds" / f"round_{rnd + 1:02d}.json").write_text(
                json_text(
                    {
                        "round": rnd + 1,
                        **{k: row[k] for k in ("range_deg", "features", "tau", "reference_score")},
                        "pseudo_labels": [
                            {
                                "id": pool[i].id,
                                "pose": pl.poses[k].tolist(),
                                "score": float(pl.score[k]),
                                "error_deg": math.degrees(float(err[k])) if pool[i].has_pose else None,
                            }
                            for k, i in enumerate(pl.index.tolist())
                        ],
                    }
                )
                + "\n"
            )
        if not pseudo:
            warn_once(
                "round %d: no unlabelled image passed the threshold (tau down to %.2f); training on the %d labelled "
                "images only",
                rnd + 1,
                pl.tau,
                len(anchors),
            )
        log.info(
            "round %d (range %.0f deg, %s features): %d of %d unlabelled images pseudo-labelled, tau %.2f%s%s",
            rnd + 1,
            ranges[rnd],
            row["features"],
            len(pl),
            len(pool),
            pl.tau,
            f", {100 * row['pseudo_acc_pi_6']:.1f}% within pi/6, median {row['pseudo_median_error_deg']:.1f} deg"
            if row["pseudo_acc_pi_6"] is not None
            else "",
            f"; diagnostic only: {100 * row['pseudo_coarse_acc_diagnostic']:.1f}% of {row['pseudo_coarse_n']} "
            "in their coarse viewpoint bin"
            if row.get("pseudo_coarse_acc_diagnostic") is not None
            else "",
        )

        # M-step: contrastive training on labelled + pseudo-labelled images (eqs. 4-5, 8)
        recs = list(anchors) + pseudo
        data = PoseImages(split, recs, flip=cfg.flip, seed=cfg.seed + 7919 * rnd, cache=cache)
        n_a, n_p = len(anchors), len(pseudo)
        w_a = max(1.0, ncfg.anchor_fraction * n_p / max(1e-9, (1 - ncfg.anchor_fraction) * n_a)) if n_p else 1.0
        weights = torch.tensor([w_a] * n_a + [1.0] * n_p, dtype=torch.double)
        gen = torch.Generator().manual_seed(cfg.seed + 1000 * (rnd + 1))
        bs = min(cfg.batch_size, len(recs)) if len(recs) > 1 else 1
        sampler = torch.utils.data.WeightedRandomSampler(
            weights, num_samples=ncfg.steps_per_round * bs, replacement=True, generator=gen
        )
        loader = torch.utils.data.DataLoader(
            data, batch_size=bs, sampler=sampler, num_workers=cfg.num_workers, drop_last=True
        )
        means = train_pass(
            model,
            loader,
            cfg,
            scale,
            gen,
            opt,
            scaler,
            f"round {rnd + 1}/{len(ranges)}: training on {n_a} + {n_p}",
            progress,
            net=net,
        )
        secs = secs_before + time.perf_counter() - t0
        row.update({f"train_{k}": v for k, v in means.items()})
        row.update(
            {
                "round_seconds": round(time.perf_counter() - tr, 1),
                "seconds": round(secs, 1),
                "peak_rss_mb": peak_rss_mb(),
                **({"processes": world} if world > 1 else {}),  # a run may resume under another number
            }
        )
        rows.append(row)
        run.log_row(row)
        run.save_checkpoint(model, opt, rnd + 1, secs)
        if run.writes:
            plot_em(rows, out / "em.png", f"NVSM {cfg.category}, {len(anchors)} labels: pseudo-labels per round")
        stop = cfg.max_minutes is not None and secs > 60 * cfg.max_minutes
        if bool(dist.broadcast_object(stop)) and rnd + 1 < len(ranges):  # rank 0's clock decides for every rank
            warn_once(
                "stopping after round %d: %.1f minutes (max_minutes=%s); run again to resume",
                rnd + 1,
                secs / 60,
                cfg.max_minutes,
            )
            break
    done = bool(rows) and rows[-1]["round"] >= len(ranges)
    if run.writes:
        model.save(
            out / "model.pt",
            "nvsm",
            {
                "train_config": asdict(cfg),
                "nvsm_config": asdict(ncfg),
                "rounds_done": rows[-1]["round"] if rows else 0,
                "rounds": len(ranges),
                "train_seconds": rows[-1]["seconds"] if rows else 0.0,
                "stopped_early": not done,
            },
        )
    return out


# --------------------------------------------------------------------------------------------
# 5. a model without feature training: ImageNet features + mesh features from the anchors
# --------------------------------------------------------------------------------------------


def fit_anchors(
    cfg,
    out: str | Path = "runs/anchors",
    progress: bool = True,
    strides: Sequence[int] = PRETRAINED_STRIDES,
    clutter_per_image: int = 20,
) -> Path:
    """The ``anchors`` method: a pose model whose features are the ImageNet trunk's own maps
    (``feature_source="imagenet"``, never trained) and whose vertex features are eq. 7's mean over
    the labelled images (:func:`anchor_mesh_features`, mirrored copies included when ``cfg.flip``);
    its clutter bank holds up to ``clutter_per_image`` feature cells per labelled view outside the
    rendered cuboid (NeMo's loss needs it: ImageNet features are non-negative, so every cell would
    otherwise favour poses that cover more cells). Pose is then render-and-compare as for NeMo.

    Rendered labels are free, so ``cfg.shots=None`` (all of them) is the intended use: the
    measurements in docs/results-real.md found these features carry
    pose from renders to real KITTI cars where features trained on renders do not.

    Writes ``config.json`` and ``model.pt`` (method ``"anchors"``) in ``out``; returns ``out``.

    Raises:
        ValueError: an unknown category, an unreadable labelled image, no labelled image.
    """
    out = Path(out)
    ds = Dataset(cfg.data)
    if cfg.category not in ds.categories:
        raise ValueError(f"category: {cfg.category!r} is not in {cfg.data} (it has {ds.categories})")
    split = ds.split(cfg.category, "train", nonempty=True)
    cache: dict = {}
    anchors, bad = _readable(split, select_records(split, cfg.shots, cfg.split_seed), cache)
    if bad:
        raise ValueError(f"{len(bad)} labelled image(s) cannot be read, e.g. {bad[0]}; fix or remove them")
    if not anchors:
        raise ValueError(f"{cfg.data}: no labelled images in {cfg.category}/train")
    seed_everything(cfg.seed)
    base = model_config_for(cfg, ds, split)
    mcfg = ModelConfig(**{**asdict(base), "feature_source": "imagenet", "imagenet_strides": check_strides(strides)})
    model = PoseModel(mcfg, pretrained=cfg.pretrained).eval()
    data = PoseImages(split, anchors, cache=cache)
    with torch.no_grad():
        fa = extract(model.features, data, batch_size=cfg.batch_size, progress=progress, desc="anchor features")
        if cfg.flip:
            fm = extract(model.features, data, flip=True, batch_size=cfg.batch_size, progress=progress, desc="mirrored")
            fa = torch.cat([fa, fm])
    poses, principal = anchor_views(anchors, cfg.flip)
    sigma, seen = anchor_mesh_features(fa, poses, principal, model.mesh, model.crop_camera(), model.stride)
    model.memory.features.copy_(torch.where((seen > 0)[:, None], sigma, model.memory.features))
    model.memory.count.copy_(seen)
    grid = Camera(mcfg.focal, mcfg.crop_size, principal.double()).for_stride(model.stride)
    frags, _, _ = rasterize(model.vertices, model.faces, poses.float(), grid, "auto")
    gen = torch.Generator().manual_seed(cfg.seed)
    cells = fa.permute(0, 2, 3, 1)  # (A, h, w, C)
    picked = []
    for i in range(cells.shape[0]):
        free = torch.nonzero(~frags.mask[i].reshape(-1)).squeeze(1)
        if free.numel():
            pick = free[torch.randperm(free.numel(), generator=gen)[:clutter_per_image]]
            picked.append(cells[i].reshape(-1, cells.shape[-1])[pick])
    if picked:
        bg = torch.cat(picked)
        model.clutter.push(bg[torch.randperm(bg.shape[0], generator=gen)[: mcfg.clutter_size]])
    out.mkdir(parents=True, exist_ok=True)
    resolved = {
        "train": asdict(cfg),
        "method": "anchors",
        "n_labelled": len(anchors),
        "anchors": sorted(r.id for r in anchors),
        "imagenet_strides": list(mcfg.imagenet_strides),
        "vertices_seen": int((seen > 0).sum()),
        "model": mcfg.to_dict(),
    }
    write_text(out / "config.json", json_text(resolved, indent=2, default=json_default) + "\n", "run configuration")
    model.save(out / "model.pt", "anchors", {"train_config": asdict(cfg), "train_seconds": 0.0, "stopped_early": False})
    log.info(
        "anchors: %d labelled images (%d views), %d of %d vertices seen, %d clutter cells",
        len(anchors),
        poses.shape[0],
        int((seen > 0).sum()),
        model.mesh.n_vertices,
        int(model.clutter.filled),
    )
    return out
