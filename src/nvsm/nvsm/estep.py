"""NVSM's E-step (paper 3.1-3.2): one round of pseudo-labelling as an object of named steps.

:class:`EStep` holds what stays fixed over a run (the settings, the cuboid and its cameras, the
device, the labelled views and the unlabelled pool); each step is a method that can be called and
tested on its own, and :meth:`EStep.run` calls them in order:

1. **mesh features** (:meth:`~EStep.anchor_features`, eq. 7 from the labelled images, over the
   ranks of a data-parallel run; :meth:`~EStep.mesh_features` on given maps; later rounds use the
   learned vertex bank, :meth:`~EStep.bank_features`, eq. 8);
2. **view synthesis** (:meth:`~EStep.views`, eq. 2): the round's synthesized poses;
3. **matching** (:meth:`~EStep.pool_features`, :meth:`~EStep.match`, eq. 3): every view against
   every unlabelled image;
4. **calibration and selection** (:meth:`~EStep.calibrate`, :meth:`~EStep.select`): the calibrated
   threshold ``tau`` picks the pseudo-labels (:mod:`nvsm.pseudo`, :mod:`nvsm.pool_select`);
5. **refinement** (:meth:`~EStep.refine`, render-and-compare from the synthesized pose;
   :meth:`~EStep.mirror_check`, the optional mirror consistency);
6. **the round's record** (:meth:`~EStep.record`, :mod:`nvsm.nvsm.record`): the log row, the round's
   file and the pseudo-labelled records the M-step trains on.

Feature functions have the signature ``features(data, flip=False, desc="features") -> (N, C, h, w)``
unit maps of a dataset's images (on the CPU: a whole pool may not fit on the device).
"""

from __future__ import annotations

import functools
import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch

from nvsm import dist
from nvsm.data.format import Annotation
from nvsm.geometry import Camera
from nvsm.mesh import CuboidMesh
from nvsm.nvsm.anchors import anchor_mesh_features
from nvsm.nvsm.config import NVSMConfig
from nvsm.nvsm.ranks import anchor_mesh_features_ranks, pool_match_scores, rank_subset, refine_owned
from nvsm.nvsm.record import RoundRecord, round_record, warn_once
from nvsm.nvsm.synthesis import round_views
from nvsm.pool_select import mirror_consistent, select_balanced, subset
from nvsm.pose import PoseConfig, PoseEstimator
from nvsm.pseudo import PseudoLabels, calibrate, select_pseudo_labels

log = logging.getLogger(__package__)

FeatureFn = Callable[..., torch.Tensor]
"""``features(data, flip=False, desc="features") -> (N, C, h, w)`` unit feature maps (CPU)."""


@dataclass
class Anchors:
    """The labelled views: ``data`` the ``A`` anchors' images, ``poses (A', 4)`` and ``principal
    (A', 2)`` float64 in :func:`nvsm.nvsm.anchors.anchor_views` order (the anchors, then with
    ``flip`` their mirrored copies, ``A' = 2 A``)."""

    data: torch.utils.data.Dataset
    poses: torch.Tensor
    principal: torch.Tensor
    flip: bool


@dataclass
class ERound:
    """One E-step's results: ``round`` (1-based), its half-range, the kind of features it matched
    with (``"imagenet"`` or ``"trained"``), the mesh features ``sigma (V, C)`` and ``seen (V,)``,
    the synthesized ``views (S, 4)`` (``on_grid``: the fixed grid), the ``scores (S, M)`` (CPU),
    the calibration ``reference`` and the selected (refined) ``labels``."""

    round: int
    range_deg: float
    features: str
    sigma: torch.Tensor
    seen: torch.Tensor
    views: torch.Tensor
    on_grid: bool
    scores: torch.Tensor
    reference: float
    labels: PseudoLabels


def refine_pseudo_labels(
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
    refined poses are returned on ``poses``' device. A pose that goes non-finite or fails keeps its
    synthesized value."""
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


class EStep:
    """NVSM's E-step with fixed settings, cuboid, cameras and device (module docstring).

    Args:
        ncfg: the settings (:class:`~nvsm.nvsm.config.NVSMConfig`).
        mesh: the cuboid (on the CPU: eq. 7 samples there).
        crop_camera: the crop camera; the feature grid is ``crop_camera.for_stride(stride)``.
        stride: the feature maps' stride.
        vertices, faces: the cuboid's vertices and faces on ``device`` (default: the mesh's).
        device: where views are synthesized, matched and refined (default: the CPU).
        anchors: the labelled views (:meth:`anchor_features` and :meth:`run` need them).
        pool: the unlabelled pool's images (:meth:`pool_features` and :meth:`run` need it).
    """

    def __init__(
        self,
        ncfg: NVSMConfig,
        mesh: CuboidMesh,
        crop_camera: Camera,
        stride: int = 8,
        vertices: torch.Tensor | None = None,
        faces: torch.Tensor | None = None,
        device: torch.device | str | None = None,
        anchors: Anchors | None = None,
        pool: torch.utils.data.Dataset | None = None,
    ) -> None:
        self.ncfg, self.mesh, self.crop_camera, self.stride = ncfg, mesh, crop_camera, stride
        self.device = torch.device("cpu") if device is None else torch.device(device)
        self.vertices = mesh.vertices if vertices is None else vertices
        self.faces = mesh.faces if faces is None else faces
        self.grid = crop_camera.for_stride(stride)
        self.anchors, self.pool = anchors, pool

    @classmethod
    def for_model(cls, model, ncfg: NVSMConfig, device: torch.device, **kw) -> EStep:
        """The E-step of a :class:`nvsm.model.PoseModel` on ``device`` (its vertices and faces,
        which must already be there; ``kw``: ``anchors``, ``pool``)."""
        return cls(ncfg, model.mesh, model.crop_camera(), model.stride, model.vertices, model.faces, device, **kw)

    @property
    def n_pool(self) -> int:
        """The number of unlabelled images."""
        if self.pool is None:
            raise ValueError("EStep: no unlabelled pool given")
        return len(self.pool)  # type: ignore[arg-type]

    # ------------------------------------------------------------------ 1. mesh features

    def anchor_features(self, features: FeatureFn) -> tuple[torch.Tensor, torch.Tensor]:
        """Eq. 7 from the labelled views (each rank extracts its share; :mod:`nvsm.nvsm.ranks`):
        ``(sigma (V, C), seen (V,))``."""
        if self.anchors is None:
            raise ValueError("EStep: no labelled views given")
        a = self.anchors
        return anchor_mesh_features_ranks(
            lambda d, flip: features(d, flip=flip),
            a.data,
            a.poses,
            a.principal,
            self.mesh,
            self.crop_camera,
            self.stride,
            flip=a.flip,
        )

    def mesh_features(
        self, fmaps: torch.Tensor, poses: torch.Tensor, principal: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Eq. 7 from given maps ``fmaps (A, C, h, w)`` at ``poses (A, 4)`` with principal points
        ``principal (A, 2)`` in one process: ``(sigma (V, C), seen (V,))``."""
        return anchor_mesh_features(fmaps, poses, principal, self.mesh, self.crop_camera, self.stride)

    @staticmethod
    def bank_features(memory) -> tuple[torch.Tensor, torch.Tensor]:
        """The vertex bank learned by moving average (eq. 8; a :class:`nvsm.memory.VertexMemory`):
        ``(sigma (V, C), seen (V,))``, zero rows for vertices never seen."""
        seen = memory.count
        return torch.where((seen > 0)[:, None], memory.features, torch.zeros_like(memory.features)), seen

    # ------------------------------------------------------------------ 2. view synthesis

    def views(self, anchor_poses: torch.Tensor, half_range_deg: float) -> tuple[torch.Tensor, bool]:
        """The synthesized poses ``(S, 4)`` of a round with half-range ``half_range_deg`` around
        ``anchor_poses (A, 4)``, and whether they are the fixed grid
        (:func:`nvsm.nvsm.synthesis.round_views`)."""
        return round_views(anchor_poses, half_range_deg, self.ncfg)

    # ------------------------------------------------------------------ 3. matching

    def pool_features(self, features: FeatureFn, flip: bool = False, desc: str = "features") -> torch.Tensor:
        """This rank's contiguous share (:func:`nvsm.dist.shard`) of the pool's feature maps (all
        of them in one process), mirrored with ``flip``."""
        return features(rank_subset(self.pool, dist.shard(self.n_pool)), flip=flip, desc=desc)

    def match(
        self, sigma: torch.Tensor, views: torch.Tensor, fmaps: torch.Tensor, n_pool: int | None = None
    ) -> torch.Tensor:
        """Eq. 3: ``(S, n_pool)`` scores (on the CPU) of the views ``(S, 4)`` synthesized with
        ``sigma (V, C)`` against this rank's share ``fmaps`` of a pool of ``n_pool`` images
        (default: :attr:`n_pool`, else every map given), gathered over the ranks."""
        if n_pool is None:
            n_pool = self.n_pool if self.pool is not None else fmaps.shape[0]
        dev = self.device
        scores = pool_match_scores(
            self.vertices, self.faces, sigma.to(dev), views.to(dev), self.grid.to(dev), fmaps, n_pool, self.ncfg.region
        )
        return scores.cpu()  # cpu: the selection indexes the pool's records

    # ------------------------------------------------------------------ 4. calibration and selection

    def calibrate(self, scores: torch.Tensor) -> float:
        """The calibration reference of ``scores (S, M)``: the ``reference_quantile`` of the pool's
        best scores (:func:`nvsm.pseudo.calibrate`)."""
        return calibrate(scores.max(0).values, self.ncfg.reference_quantile)

    def select(self, scores: torch.Tensor, views: torch.Tensor, reference: float) -> PseudoLabels:
        """Pseudo-labels from ``scores (S, M)`` divided by ``reference``: the best images per view
        that reach ``tau`` (lowered when too few do), or with ``balance_views`` the best per
        predicted 8-bin view. A reference that is not positive selects nothing."""
        c = self.ncfg
        if not math.isfinite(reference) or reference <= 0:
            scores = torch.full_like(scores, -1.0)
        elif c.balance_views > 0:
            return select_balanced(scores / reference, views, c.balance_views, c.tau_min)
        else:
            scores = scores / reference
        return select_pseudo_labels(
            scores,
            views,
            tau=c.tau,
            per_pose=c.per_pose,
            min_pseudo=c.min_pseudo,
            tau_min=c.tau_min,
            tau_decrement=c.tau_decrement,
        )

    # ------------------------------------------------------------------ 5. refinement

    def refine(
        self, labels: PseudoLabels, fmaps: torch.Tensor, sigma: torch.Tensor, clutter: torch.Tensor | None
    ) -> PseudoLabels:
        """``labels`` with their poses refined by ``refine_steps`` render-and-compare steps from the
        synthesized pose (each rank refines those of its share ``fmaps`` of the pool; nothing with
        ``refine_steps=0`` or no label). ``labels`` is updated in place and returned."""
        if self.ncfg.refine_steps > 0 and len(labels):
            step = functools.partial(
                refine_pseudo_labels,
                sigma=sigma,
                clutter=clutter,
                vertices=self.vertices,
                faces=self.faces,
                grid=self.grid,
                steps=self.ncfg.refine_steps,
            )
            labels.poses = refine_owned(labels.index, labels.poses, fmaps, self.n_pool, step)
        return labels

    def mirror_check(
        self, labels: PseudoLabels, features: FeatureFn, sigma: torch.Tensor, views: torch.Tensor, rnd: int
    ) -> PseudoLabels:
        """With ``mirror_tolerance_deg``: the labels whose mirrored image matches the mirrored
        azimuth (:func:`nvsm.pool_select.mirror_consistent`); ``labels`` itself otherwise."""
        if self.ncfg.mirror_tolerance_deg is None or not len(labels):
            return labels
        fm = self.pool_features(features, flip=True, desc=f"round {rnd + 1}: mirrored")
        ms = self.match(sigma, views, fm)
        kept = subset(labels, mirror_consistent(labels, ms, views, self.ncfg.mirror_tolerance_deg))
        log.info("round %d: %d of %d pseudo-labels mirror-consistent", rnd + 1, len(kept), len(labels))
        return kept

    # ------------------------------------------------------------------ all steps, and the record

    def run(
        self,
        rnd: int,
        half_range_deg: float,
        features: FeatureFn,
        imagenet: bool,
        bank: tuple[torch.Tensor, torch.Tensor] | None = None,
        clutter: torch.Tensor | None = None,
    ) -> ERound:
        """Round ``rnd`` (0-based) of pseudo-labelling with ``features``: mesh features from the
        anchors (``bank=None``) or the given bank ``(sigma, seen)``, views, matching, selection,
        refinement (with the ``clutter`` mean feature, or none) and the mirror check.

        Raises:
            ValueError: the E-step was built without labelled views or pool.
        """
        if self.anchors is None or self.pool is None:
            raise ValueError("EStep.run: needs the labelled views (anchors) and the unlabelled pool (pool)")
        sigma, seen = self.anchor_features(features) if bank is None else bank
        fp = self.pool_features(features, desc=f"round {rnd + 1}: unlabelled features")
        views, on_grid = self.views(self.anchors.poses, half_range_deg)
        if on_grid:
            log.info(
                "round %d: %d anchor views: matching against the %d-view grid",
                rnd + 1,
                self.anchors.poses.shape[0],
                views.shape[0],
            )
        scores = self.match(sigma, views, fp)
        ref = self.calibrate(scores)
        if not math.isfinite(ref) or ref <= 0:
            warn_once("round %d: match scores are not positive (reference %.3g); no pseudo-labels", rnd + 1, ref)
        labels = self.refine(self.select(scores, views, ref), fp, sigma, clutter)
        del fp
        labels = self.mirror_check(labels, features, sigma, views, rnd)
        if labels.lowered:
            c = self.ncfg
            warn_once(
                "round %d: fewer than %d images passed tau=%.2f; lowered it to %.2f",
                rnd + 1,
                c.min_pseudo,
                c.tau,
                labels.tau,
            )
        kind = "imagenet" if imagenet else "trained"
        return ERound(rnd + 1, half_range_deg, kind, sigma, seen, views, on_grid, scores, ref, labels)

    def record(self, er: ERound, pool: Sequence[Annotation]) -> RoundRecord:
        """The round's record (:func:`nvsm.nvsm.record.round_record`) for the pool's records
        ``pool`` (their ground truth, where they have one, only to report)."""
        return round_record(er, pool, self.ncfg.warmup_steps if er.round == 1 else 0)
