"""How the paper's KITTI protocol (:mod:`nvsm.kitti_protocol`) trains: its methods, budgets and
profiles (torch-free, as every module of :mod:`nvsm.configs`: ``nvsm kitti-protocol --help`` lists
them without importing torch). The names are also importable from :mod:`nvsm.kitti_protocol`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

__all__ = ["METHODS", "PROFILES", "SHOTS", "ProtocolProfile"]

METHODS = ("nemo", "nvsm")
"""The methods the protocol trains and compares."""
SHOTS = (7, 20, 50)
"""The paper's KITTI budgets."""


@dataclass
class ProtocolProfile:
    """How the protocol's models train (``default``: ``nvsm demo --real``'s settings)."""

    name: str
    nemo_steps: int = 300
    """NeMo's training steps (batches) on the labelled split."""
    warmup_steps: int = 300
    """NVSM's steps on the labelled split before its first round (0: the paper's ImageNet start)."""
    rounds: int = 3
    steps_per_round: int = 100
    freeze_stages: int = -1
    """:attr:`nvsm.train.TrainConfig.freeze_stages` (-1: the whole ImageNet trunk frozen)."""
    train_kwargs: dict[str, Any] = field(default_factory=dict)
    """More :class:`nvsm.train.TrainConfig` fields (tests: tiny random models)."""
    nvsm_kwargs: dict[str, Any] = field(default_factory=dict)
    """More :class:`nvsm.nvsm.NVSMConfig` fields (e.g. the real-pool options)."""


PROFILES = {
    "default": ProtocolProfile("default"),
    "short": ProtocolProfile("short", nemo_steps=150, warmup_steps=150, rounds=2, steps_per_round=60),
    "quick": ProtocolProfile(
        "quick",
        nemo_steps=4,
        warmup_steps=2,
        rounds=1,
        steps_per_round=3,
        train_kwargs=dict(batch_size=8, dim=32, n_vertices=300, clutter_size=128, bg_per_image=4),
        nvsm_kwargs=dict(elevation_offsets_deg=(0.0,)),
    ),
}
