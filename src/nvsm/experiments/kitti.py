"""``nvsm kitti-protocol``'s experiment (:class:`ProtocolProfile`): NeMo and NVSM from a few real
KITTI labels, each a run of the method registry (:func:`fewshot_run`)."""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from nvsm.configs.kitti_protocol import METHODS, PROFILE_SETTINGS, SHOTS
from nvsm.configs.nvsm import NVSMConfig
from nvsm.configs.train import TrainConfig
from nvsm.experiments.base import Experiment, Run, check_section
from nvsm.methods import Task

__all__ = ["METHODS", "PROFILES", "SHOTS", "ProtocolProfile", "fewshot_run"]


@dataclass
class ProtocolProfile(Experiment):
    """How the protocol's models train (``default``: ``nvsm demo --real``'s settings)."""

    kind: ClassVar[str] = "kitti-protocol"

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

    def __post_init__(self) -> None:
        """Check the sections against their classes (names, types, ranges).

        Raises:
            ValueError: naming the section and the setting.
        """
        owned = ("data", "category", "method", "shots", "seed", "split_seed", "epochs", "freeze_stages")
        check_section("train_kwargs", self.train_kwargs, TrainConfig, owned, data=".", category="car")
        own = ("rounds", "steps_per_round", "warmup_steps", "initial_features")
        check_section("nvsm_kwargs", self.nvsm_kwargs, NVSMConfig, own)


PROFILES = {name: ProtocolProfile(name, **copy.deepcopy(kw)) for name, kw in PROFILE_SETTINGS.items()}
"""``nvsm kitti-protocol --profile``'s profiles (:data:`nvsm.configs.kitti_protocol.PROFILE_SETTINGS`, checked)."""


def fewshot_run(
    method: str, data: str | Path, prof: ProtocolProfile, seed: int = 0, category: str | None = None, folder: str = ""
) -> Run:
    """The run of ``method`` (``nemo`` or ``nvsm``) on a protocol dataset ``data``
    (:func:`nvsm.data.protocol.protocol_dataset`): NeMo on every record of its ``train`` split (the
    few real labels and any rendered ones), NVSM on the same labels plus its pool split. ``category``:
    the dataset's one category (read from ``data`` when ``None``).

    Raises:
        ValueError: an unknown method, or a dataset of more than one category.
    """
    if method not in METHODS:
        raise ValueError(f"method: must be one of {METHODS}, got {method!r}")
    data = Path(data)
    category = category or _category(data)
    base = dict(
        data=str(data),
        category=category,
        shots=None,
        seed=seed,
        split_seed=seed,
        freeze_stages=prof.freeze_stages,
        **prof.train_kwargs,
    )
    if method == "nemo":
        from nvsm.data.format import Dataset  # the data's modules where they run (nvsm --help stays light)

        n_train = len(Dataset(data).split(category, "train").records)
        bs = base.get("batch_size", TrainConfig.batch_size)
        epochs = max(1, -(-prof.nemo_steps * bs // n_train))  # ceil(steps * batch / images)
        cfg = TrainConfig(method="nemo", epochs=epochs, **base)
        task = Task(str(data), (category,), None, seed)
        return Run(folder or method, "nemo", task, {"train": cfg, "final_passes": None})
    ncfg = NVSMConfig(
        rounds=prof.rounds,
        steps_per_round=prof.steps_per_round,
        warmup_steps=prof.warmup_steps,
        initial_features="model" if prof.warmup_steps > 0 else "imagenet",
        **prof.nvsm_kwargs,
    )
    from nvsm.data.protocol import POOL_SPLIT

    task = Task(str(data), (category,), None, seed, unlabelled=str(data), unlabelled_split=POOL_SPLIT)
    return Run(folder or method, "nvsm", task, {"train": TrainConfig(method="nvsm", **base), "nvsm": ncfg})


def _category(data: Path) -> str:
    from nvsm.data.format import Dataset

    cats = Dataset(data).categories
    if len(cats) != 1:
        raise ValueError(f"{data}: a protocol dataset holds one category, this one has {cats}")
    return cats[0]
