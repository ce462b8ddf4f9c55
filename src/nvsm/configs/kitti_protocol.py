"""The paper's KITTI protocol (:mod:`nvsm.kitti_protocol`): its methods, budgets and profiles
(torch-free, as every module of :mod:`nvsm.configs`). Its profiles are experiments of the one
registry (:class:`nvsm.experiments.kitti.ProtocolProfile`, built from :data:`PROFILE_SETTINGS`); the
names are also importable from :mod:`nvsm.kitti_protocol`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from nvsm.settings import setting, validate

__all__ = ["METHODS", "PROFILE_NAMES", "PROFILE_SETTINGS", "PROTOCOL_OPTIONS", "SHOTS", "ProtocolSettings"]

METHODS = ("nemo", "nvsm")
"""The methods the protocol trains and compares."""
SHOTS = (7, 20, 50)
"""The paper's KITTI budgets."""

PROFILE_SETTINGS: dict[str, dict[str, Any]] = {
    "default": {},
    "short": dict(nemo_steps=150, warmup_steps=150, rounds=2, steps_per_round=60),
    "quick": dict(
        nemo_steps=4,
        warmup_steps=2,
        rounds=1,
        steps_per_round=3,
        train_kwargs=dict(batch_size=8, dim=32, n_vertices=300, clutter_size=128, bg_per_image=4),
        nvsm_kwargs=dict(elevation_offsets_deg=(0.0,)),
    ),
}
"""``nvsm kitti-protocol --profile``'s profiles: each one's settings over
:class:`~nvsm.experiments.kitti.ProtocolProfile`'s defaults (``default``: ``nvsm demo --real``'s
settings; ``quick``: a tiny random model for tests). Plain data, so that the command's options
need no torch; :data:`nvsm.experiments.kitti.PROFILES` makes (and checks) them."""
PROFILE_NAMES = tuple(sorted(PROFILE_SETTINGS))
"""The profiles' names (``nvsm kitti-protocol --profile``'s choices)."""


@dataclass(frozen=True)
class ProtocolSettings:
    """The settings of one protocol run (``nvsm kitti-protocol``) besides its data, validated when
    built (:func:`nvsm.settings.validate`): the one source of their defaults, those of the command's
    options (:func:`nvsm.settings.add_override_arguments`) and of :func:`nvsm.kitti_protocol.run_protocol`."""

    out: str = setting("runs/kitti-protocol", "output folder (default: {default})")
    shots: tuple[int, ...] = setting(SHOTS, "labelled real cars per budget (default: {default})", low=1)
    methods: tuple[str, ...] = setting(METHODS, "the methods to train (default: {default})", choices=METHODS)
    extra_labelled: tuple[str, ...] = setting((), "e.g. rendered labels (same scale)", metavar="DATA")
    extra_unlabelled: tuple[str, ...] = setting((), "more pool images", metavar="DATA[:SPLIT]")
    profile: str = setting("default", "how the models train (default: {default})", choices=PROFILE_NAMES)
    seed: int = setting(0, "seed of the labelled cars' choice and of training (default: {default})")

    def __post_init__(self) -> None:
        validate(self)  # every field's type, range and choices, naming the field


PROTOCOL_OPTIONS = tuple(ProtocolSettings.__dataclass_fields__)
"""The :class:`ProtocolSettings` fields ``nvsm kitti-protocol`` has an option for (all, in this order)."""
