"""``nvsm demo``'s experiment (:class:`DemoProfile`): NeMo and NVSM from the same few labels, as two
runs of the method registry (:meth:`DemoProfile.runs`)."""

from __future__ import annotations

from dataclasses import KW_ONLY, dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from nvsm.experiments.base import Experiment, Run, check_section
from nvsm.methods import Task
from nvsm.nvsm import NVSMConfig
from nvsm.train import TrainConfig

__all__ = ["PROFILES", "DemoProfile"]

_RUN_OWNED = ("data", "category", "method", "shots", "seed", "split_seed", "device")
""":class:`~nvsm.train.TrainConfig` fields that the demo sets per run (from its arguments)."""


@dataclass
class DemoProfile(Experiment):
    """What the demo trains and measures (``default`` and ``quick``); every training setting it does
    not name is the library default (:class:`~nvsm.train.TrainConfig`, :class:`~nvsm.nvsm.NVSMConfig`)."""

    kind: ClassVar[str] = "demo"

    name: str
    data_train: int
    """Rendered training images per occlusion level when the demo builds a small car-only set (``quick``)."""
    data_test: int
    _: KW_ONLY  # the rest by name
    nemo_steps: int
    """NeMo's training steps (epochs of the few labels: one step each when ``shots`` <= batch size)."""
    nvsm_rounds: int | None
    """:attr:`nvsm.nvsm.NVSMConfig.rounds`."""
    nvsm_steps_per_round: int
    eval_levels: tuple[int, ...] | None
    """Occlusion levels evaluated (``None``: all)."""
    matching_anchors: int
    train_kwargs: dict[str, Any] = field(default_factory=dict)
    """Extra :class:`nvsm.train.TrainConfig` fields (tests: tiny random models)."""
    nvsm_kwargs: dict[str, Any] = field(default_factory=dict)
    """Extra :class:`nvsm.nvsm.NVSMConfig` fields."""

    def __post_init__(self) -> None:
        """Check the sections against their classes (names, types, ranges), so a wrong profile
        fails when it is made.

        Raises:
            ValueError: naming the section and the setting.
        """
        check_section("train_kwargs", self.train_kwargs, TrainConfig, (*_RUN_OWNED, "epochs"), data=".", category="car")
        check_section(
            "nvsm_kwargs",
            self.nvsm_kwargs,
            NVSMConfig,
            ("rounds", "steps_per_round"),
            rounds=self.nvsm_rounds,
            steps_per_round=self.nvsm_steps_per_round,
        )

    def runs(self, data: str | Path, category: str, shots: int, seed: int, device: str = "cpu") -> dict[str, Run]:
        """The demo's two runs (folder -> :class:`~nvsm.experiments.base.Run`): ``nemo``, NeMo on
        the ``shots`` labelled images alone, and ``nvsm``, NVSM on them plus the rest of the
        training split unlabelled; both drawn with ``seed`` and trained on ``device``."""
        base = dict(data=str(data), category=category, shots=shots, seed=seed, split_seed=seed, **self.train_kwargs)
        base["device"] = device
        task = Task(str(data), (category,), shots, seed)
        nemo = TrainConfig(method="nemo", epochs=self.nemo_steps, **base)  # shots <= batch size: one step an epoch
        ncfg = NVSMConfig(rounds=self.nvsm_rounds, steps_per_round=self.nvsm_steps_per_round, **self.nvsm_kwargs)
        return {
            "nemo": Run("nemo", "nemo", task, {"train": nemo, "final_passes": None}),
            "nvsm": Run("nvsm", "nvsm", task, {"train": TrainConfig(method="nvsm", **base), "nvsm": ncfg}),
        }


PROFILES = {
    "default": DemoProfile(
        "default",
        data_train=600,
        data_test=200,
        nemo_steps=300,
        nvsm_rounds=None,
        nvsm_steps_per_round=100,
        eval_levels=None,
        matching_anchors=20,
    ),
    "quick": DemoProfile(
        "quick",
        data_train=160,
        data_test=40,
        nemo_steps=40,
        nvsm_rounds=2,
        nvsm_steps_per_round=25,
        eval_levels=(0,),
        matching_anchors=8,
    ),
}
"""``nvsm demo``'s profiles (``--quick``: ``quick``)."""
