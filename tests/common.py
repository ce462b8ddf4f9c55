"""What the tests share: the tiny rendered dataset's settings and the tiny training settings, written
once. ``conftest.py`` builds the datasets (session fixtures ``tiny_data`` and ``tiny_data_car_boat``);
the training settings come in every form a test needs, all from :data:`TINY_TRAIN`: a
:class:`~nvsm.train.TrainConfig` (:func:`tiny_train_config`), the keyword arguments of a demo or bench
profile (:func:`tiny_train_kwargs`), the sections of a run file (:func:`run_sections`) and ``nvsm
train`` flags (:func:`train_flags`).

Import it as ``from common import ...`` (pytest puts ``tests/`` on ``sys.path``, as for
``conftest.py``).
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any

TINY_DATA: dict[str, Any] = dict(categories=("car",), n_train=12, n_test=3, scale=0.25, seed=1, procedural=True)
"""The tiny rendered dataset (``nvsm.data.synth``, procedural cars at a quarter scale): 12 training
images (occlusion level 0) and 3 test images at each of the 4 occlusion levels (12), built in seconds."""

TINY_CAR_BOAT: dict[str, Any] = dict(categories=("car", "boat"), n_train=10, seed=3)
"""What the two-category tiny dataset changes in :data:`TINY_DATA`: cars and boats, 10 training
images each (the bench pools two categories; the builder writes several)."""

TINY_TRAIN: dict[str, Any] = dict(
    batch_size=4, pretrained=False, dim=16, n_vertices=300, clutter_size=64, bg_per_image=4
)
"""A tiny model and loss (random weights, 16 feature channels, 300 vertices): a training step in a
fraction of a second on the CPU. What the training settings of a test add to the defaults."""


def tiny_synth_config(**overrides: Any):
    """:data:`TINY_DATA` with ``overrides``, as a :class:`~nvsm.data.synth.SynthConfig`."""
    from nvsm.data.synth import SynthConfig

    return SynthConfig(**{**TINY_DATA, **overrides})


def tiny_train_kwargs(**overrides: Any) -> dict[str, Any]:
    """:data:`TINY_TRAIN` with ``overrides`` (what the profiles' ``train_kwargs`` take)."""
    return {**TINY_TRAIN, **overrides}


def tiny_train_config(data: str | Path, **overrides: Any):
    """The tiny :class:`~nvsm.train.TrainConfig`: the cars of ``data`` (as ``str(data)``) with
    :data:`TINY_TRAIN`; ``overrides`` win."""
    from nvsm.train import TrainConfig

    return TrainConfig(**{"data": str(data), "category": "car", **tiny_train_kwargs(**overrides)})


def run_sections(**overrides: Any) -> dict[str, dict[str, Any]]:
    """:data:`TINY_TRAIN` with ``overrides`` nested by section, as a run file holds them
    (``{"model": {...}, "loss": {...}, "optimisation": {...}}``; see :mod:`nvsm.config`)."""
    from nvsm.train import TrainConfig

    section = {f.name: f.metadata.get("section") for f in dataclasses.fields(TrainConfig)}
    out: dict[str, dict[str, Any]] = {}
    for name, value in tiny_train_kwargs(**overrides).items():
        out.setdefault(section[name], {})[name] = value
    return out


def train_flags(**overrides: Any) -> list[str]:
    """:data:`TINY_TRAIN` with ``overrides`` as ``nvsm train`` flags (``--batch-size 4 --no-pretrained
    ...``; true and false settings as ``--NAME`` and ``--no-NAME``)."""
    flags = []
    for name, value in tiny_train_kwargs(**overrides).items():
        flag = name.replace("_", "-")
        if isinstance(value, bool):
            flags.append(f"--{flag}" if value else f"--no-{flag}")
        else:
            flags += [f"--{flag}", str(value)]
    return flags


def shared_data(*parts: str) -> Path | None:
    """``$NVSM_SHARED/parts...`` (the shared data folder: real frames and photographs, never in the
    repository; ``conftest.py`` sets the variable to ``../shared`` beside the repository when that
    exists) when it exists, else ``None`` (the tests that need it skip)."""
    root = os.environ.get("NVSM_SHARED")
    if not root:
        return None
    path = Path(root).joinpath(*parts)
    return path if path.exists() else None
