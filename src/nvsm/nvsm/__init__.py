r"""NVSM: neural view synthesis and matching, pseudo-labels, and the EM-type training (paper 3.1-3.3).

The package, along the method's parts:

* :mod:`~nvsm.nvsm.anchors`: **mesh features from the anchors** (eqs. 1 and 7): project the
  cuboid's vertices with each labelled image's pose, keep the visible ones, sample the image's unit
  feature map there and average over the anchors (a vertex no anchor sees gets a zero feature and
  is never drawn); the labelled views, mirrored by default (``flip_anchors``: a left-right mirrored
  labelled image is a labelled image of the mirrored pose ``(2 pi - a, e, -theta)``).
* :mod:`~nvsm.nvsm.synthesis`: **neural view synthesis** (eq. 2): the cuboid at ``theta + delta``
  (azimuth offsets every 10 degrees within the round's half-range ``R``, elevation offsets around
  the anchor's), rasterised into stride-8 feature maps; the round schedule ``R_r = start_range +
  r * range_step`` until the anchors' ranges cover every azimuth, then 180 degrees.
* :mod:`~nvsm.nvsm.matching`: **spatial matching** (eq. 3): the mean cosine similarity of a
  synthesized view and an unlabelled map over the cells the object covers (``region="object"``)
  or all cells (``"full"``, the paper's literal eq. 3).
* :mod:`~nvsm.nvsm.ranks`: the same steps over the ranks of a data-parallel run (``torchrun``;
  docs/distributed.md): each rank extracts its share of the anchors and of the pool, scores and
  refines its share, and every rank holds and selects one process's pseudo-labels.
* :mod:`~nvsm.nvsm.estep`: **the E-step** as an object of named steps
  (:class:`~nvsm.nvsm.estep.EStep`: mesh features, views, matching, calibration and selection,
  refinement, the round's record, :mod:`~nvsm.nvsm.record`).
* :mod:`~nvsm.nvsm.em`: **the EM-type training** (section 3.3, :func:`train_nvsm`): each round
  re-labels the whole pool with the current features (E-step), then trains the feature extractor
  with NeMo's contrastive loss (eqs. 4-5, :mod:`nvsm.losses`) on the labelled plus pseudo-labelled
  images, updating the vertex features by moving average (eq. 8) (M-step, :func:`~nvsm.nvsm.em.m_step`);
  :mod:`~nvsm.nvsm.inputs` loads and checks the labelled images and the pool.
* :mod:`~nvsm.nvsm.anchors_model`: the ``anchors`` method (:func:`fit_anchors`), ImageNet features
  and eq. 7 without feature training.

**Pseudo-labels.** Every unlabelled image is assigned the synthesized pose it matches best; for
each pose the ``per_pose`` best of its images whose calibrated score reaches ``tau`` become
pseudo-labelled with that pose. Raw cosine levels depend on the feature extractor (ImageNet trunk
features of 152 channels score around 0.4, trained 128-d ones above 0.9), so ``tau`` applies to each
image's best score divided by the ``reference_quantile`` (0.95) quantile of the pool's best scores
in that round: ``tau = 0.9`` reads "at least 90% of the score that the best-matching 5% of the
unlabelled images reach". (A first design divided by the labelled images' leave-one-out scores at
their true poses; with 7 labels spread over the pose space those references were far below the
pool's scores, and ``tau`` selected nearly everything.) If fewer than ``min_pseudo`` images pass,
``tau`` is lowered by ``tau_decrement`` down to ``tau_min``; a round in which nothing passes even
then trains on the labelled images only and says so in the log.

The unlabelled pool is the rest of the training split, or another dataset's split (``unlabelled``,
e.g. real photos; :func:`unlabelled_pool`) whose labels, if any, are never used. The first round
matches with the backbone's ImageNet trunk features
(:meth:`nvsm.backbones.FeatureExtractor.pretrained_features`) and mesh features from the anchors;
later rounds use the trained features and the learned vertex bank. After the last round, pose is
estimated by render-and-compare with the learned mesh features (:mod:`nvsm.pose`), exactly as for
NeMo, so ``nvsm eval`` and ``nvsm predict`` work on NVSM runs unchanged.

Every name below is importable from ``nvsm.nvsm`` itself.
"""

from __future__ import annotations

from nvsm.nvsm.anchors import (
    anchor_feature_sums,
    anchor_mesh_features,
    anchor_views,
    max_spread_deg,
    mesh_features_from_sums,
)
from nvsm.nvsm.anchors_model import fit_anchors
from nvsm.nvsm.config import REGIONS, RESUME_FREE, NVSMConfig
from nvsm.nvsm.em import Stage, Trainer, e_step, m_step, run_em, train_nvsm
from nvsm.nvsm.estep import Anchors, ERound, EStep, refine_pseudo_labels
from nvsm.nvsm.inputs import readable, unlabelled_pool
from nvsm.nvsm.matching import match_scores, score_poses
from nvsm.nvsm.ranks import anchor_mesh_features_ranks, pool_match_scores, rank_subset, refine_owned
from nvsm.nvsm.record import RoundRecord, pseudo_coarse_diagnostic, round_record, warn_once
from nvsm.nvsm.synthesis import (
    SynthViews,
    azimuth_offsets,
    coverage_range_deg,
    grid_poses,
    range_schedule,
    round_views,
    synthesis_poses,
    synthesize_views,
)
from nvsm.pseudo import PseudoLabels, calibrate, pseudo_record, select_pseudo_labels
from nvsm.viz import plot_em

__all__ = [
    "REGIONS",
    "RESUME_FREE",
    "Anchors",
    "ERound",
    "EStep",
    "NVSMConfig",
    "PseudoLabels",
    "RoundRecord",
    "Stage",
    "SynthViews",
    "Trainer",
    "anchor_feature_sums",
    "anchor_mesh_features",
    "anchor_mesh_features_ranks",
    "anchor_views",
    "azimuth_offsets",
    "calibrate",
    "coverage_range_deg",
    "e_step",
    "fit_anchors",
    "grid_poses",
    "m_step",
    "match_scores",
    "max_spread_deg",
    "mesh_features_from_sums",
    "plot_em",
    "pool_match_scores",
    "pseudo_coarse_diagnostic",
    "pseudo_record",
    "range_schedule",
    "rank_subset",
    "readable",
    "refine_owned",
    "refine_pseudo_labels",
    "round_record",
    "round_views",
    "run_em",
    "score_poses",
    "select_pseudo_labels",
    "synthesis_poses",
    "synthesize_views",
    "train_nvsm",
    "unlabelled_pool",
    "warn_once",
]
