"""NVSM's pseudo-labelling and EM settings (:class:`NVSMConfig`; torch-free, as every module of
:mod:`nvsm.configs`: ``nvsm train --help`` builds its options from it without importing torch).

:class:`NVSMConfig` is also importable as :class:`nvsm.nvsm.NVSMConfig`, where the EM training runs.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from nvsm.configs.model import PRETRAINED_STRIDES, check_strides
from nvsm.settings import default_of, setting, validate

__all__ = ["DEFAULT_TAU", "REGIONS", "NVSMConfig"]

REGIONS = ("object", "full")
"""The cells a matching score averages (:func:`nvsm.nvsm.matching.match_scores`): the object's, or all."""


@dataclass
class NVSMConfig:
    """NVSM's pseudo-labelling and EM settings (saved in the run's ``config.json``).

    Attributes:
        rounds: EM rounds (pseudo-label, then train). ``None``: until the pose space is covered,
            then ``extra_rounds`` more.
        extra_rounds: rounds at full coverage when ``rounds`` is ``None``.
        start_range_deg: half-range ``R`` of the azimuth offsets in the first round.
        range_step_deg: ``R`` grows by this after each round (the paper: 10 degrees).
        sample_step_deg: spacing of the azimuth offsets (the paper: 10 degrees).
        elevation_offsets_deg: elevation offsets around each anchor's elevation.
        tau: the threshold on calibrated scores (the paper: 0.9).
        reference_quantile: the calibration reference, a quantile of the pool's best scores.
        tau_min, tau_decrement, min_pseudo: how ``tau`` is lowered when fewer than ``min_pseudo``
            images pass.
        per_pose: at most this many pseudo-labels per synthesized view (the paper: 20-50).
        region: ``"object"`` or ``"full"`` (see :func:`nvsm.nvsm.matching.match_scores`).
        flip_anchors: add the mirrored anchors as labelled views.
        initial_features: ``"imagenet"`` (the trunk's ImageNet features in the first round) or
            ``"model"`` (the model's own features, random decoder included).
        steps_per_round: training steps (batches) per round.
        warmup_steps: training steps on the labelled images alone before round 1 (0: the paper).
        anchor_fraction: the labelled images' share of each round's training samples (at least
            their natural share).
    """

    rounds: int | None = setting(
        None, help="EM rounds (none: until the pose space is covered, then extra_rounds more)", section="nvsm", low=1
    )
    extra_rounds: int = setting(2, help="rounds at full coverage when rounds is none", section="nvsm", low=0)
    start_range_deg: float = setting(
        10.0, help="azimuth half-range of the first round, degrees", section="nvsm", low=0, flag="--start-range"
    )
    range_step_deg: float = setting(
        10.0, help="the half-range grows by this after each round, degrees", section="nvsm", low=0, low_open=True
    )
    sample_step_deg: float = setting(
        10.0, help="spacing of the synthesized azimuths, degrees", section="nvsm", low=0, low_open=True
    )
    elevation_offsets_deg: tuple[float, ...] = setting(
        (-20.0, -10.0, 0.0, 10.0, 20.0),
        section="nvsm",
        help="elevation offsets around each anchor's elevation, degrees",
    )
    tau: float = setting(0.9, help="threshold on calibrated match scores", section="nvsm", low=0, low_open=True)
    reference_quantile: float = setting(
        0.95, help="the calibration reference: this quantile of the pool's best scores", section="nvsm", low=0, high=1
    )
    tau_min: float = setting(
        0.5,
        help="tau is lowered down to this when fewer than min_pseudo images pass",
        section="nvsm",
        low=0,
        low_open=True,
    )
    tau_decrement: float = setting(0.05, help="step by which tau is lowered", section="nvsm", low=0, low_open=True)
    min_pseudo: int = setting(7, help="fewest pseudo-labels a round aims for", section="nvsm", low=0)
    per_pose: int = setting(20, help="at most this many pseudo-labels per synthesized view", section="nvsm", low=1)
    region: str = setting("object", help="cells averaged by the matching score", section="nvsm", choices=REGIONS)
    flip_anchors: bool = setting(True, help="add the mirrored anchors as labelled views", section="nvsm")
    initial_features: str = setting(
        "imagenet",
        help="features of the first round's matching: the trunk's ImageNet features or the model's own",
        section="nvsm",
        choices=("imagenet", "model"),
    )
    imagenet_strides: tuple[int, ...] = setting(
        PRETRAINED_STRIDES,
        section="nvsm",
        choices=(8, 16, 32),
        help="trunk strides of the first round's ImageNet features",
    )
    """The trunk strides whose ImageNet maps the first round matches with
    (:meth:`nvsm.backbones.FeatureExtractor.pretrained_features`)."""
    steps_per_round: int = setting(100, help="training steps (batches) per round", section="nvsm", low=1)
    anchor_fraction: float = setting(
        0.1, help="the labelled images' share of each round's training samples", section="nvsm", low=0, high=1
    )
    warmup_steps: int = setting(
        0, help="training steps on the labelled images alone before round 1 (0: the paper)", section="nvsm", low=0
    )
    """Train this many steps on the labelled images alone before the first round (as NeMo's
    training on the labels). 0 is the paper: the first round matches with ImageNet features and
    the first training already mixes in its pseudo-labels. With ``initial_features="model"`` the
    first round then matches with the warmed-up model's features."""
    max_views: int = setting(
        20000,
        help="a round at full range whose anchor-centred views would number more than this "
        "(e.g. --shots all: 1200 views x 36 x 5) matches against the fixed grid instead",
        section="nvsm",
        low=1,
    )
    grid_elevations_deg: tuple[float, ...] = setting(
        (0.0, 10.0, 20.0, 30.0),
        help="elevations of that grid (azimuths every sample_step_deg, in-plane rotation 0)",
        section="nvsm",
    )
    refine_steps: int = setting(
        30,
        help="render-and-compare steps refining each pseudo-label (0: the paper's synthesized pose)",
        section="nvsm",
        low=0,
    )
    """Refine each pseudo-label by this many render-and-compare steps (:mod:`nvsm.pose`) from its
    synthesized pose, with the round's features and mesh features. 0 gives the paper's
    pseudo-label, the synthesized pose itself (quantised to the 10-degree synthesis grid); on the
    rendered cars refinement raised the final L0 accuracy from 61.5% to 75.0% (README)."""
    balance_views: int = setting(
        0,
        help="keep at most this many pseudo-labels per predicted 8-bin view, best first, down to tau_min "
        "(nvsm.pool_select; 0: the paper's selection per synthesized view)",
        section="nvsm",
        low=0,
    )
    mirror_tolerance_deg: float | None = setting(
        None,
        help="keep a pseudo-label only if its mirrored image matches the mirrored azimuth within this many "
        "degrees (nvsm.pool_select; none: off)",
        section="nvsm",
        low=0,
    )

    def __post_init__(self) -> None:
        validate(self)  # every field's type, range and choices, naming the field (nvsm.settings)
        if not 0 < self.tau_min <= self.tau:
            raise ValueError(f"tau_min: must lie in (0, tau], got {self.tau_min}")
        self.elevation_offsets_deg = tuple(float(x) for x in self.elevation_offsets_deg)
        self.grid_elevations_deg = tuple(float(x) for x in self.grid_elevations_deg)
        if not self.grid_elevations_deg or self.max_views < 1:
            raise ValueError("grid_elevations_deg: needs at least one elevation, and max_views at least 1")
        self.imagenet_strides = check_strides(self.imagenet_strides, "imagenet_strides")


DEFAULT_TAU: float = default_of(next(f for f in dataclasses.fields(NVSMConfig) if f.name == "tau"))
"""The pseudo-label threshold's one default (:attr:`NVSMConfig.tau`'s), shared by every method and the bench."""
