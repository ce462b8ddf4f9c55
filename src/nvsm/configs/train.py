"""The training settings of a pose model (:class:`TrainConfig`; torch-free, as every module of
:mod:`nvsm.configs`: ``nvsm train --help`` builds its options from it without importing torch).

:class:`TrainConfig` is also importable as :class:`nvsm.train.TrainConfig`, where the training runs.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from nvsm.configs.model import MESH_KINDS
from nvsm.settings import setting, validate

__all__ = ["TrainConfig"]


@dataclass
class TrainConfig:
    """Training settings (all saved in the run's ``config.json``), validated when built
    (:func:`nvsm.settings.validate`: a wrong type or range raises naming the field). The sections
    (``data``, ``model``, ``loss``, ``optimisation``) group them in run files and ``nvsm train --help``."""

    data: str | Path = setting(help="the dataset folder", section="data")
    category: str = setting(help="the category to train", section="data")
    method: str = setting("nemo", help="the method (nvsm.methods) these settings are for", cli=False)
    shots: int | None = setting(
        None,
        help="train on this many labelled images only (a few-shot split drawn with "
        "split_seed); 'all': every labelled training image",
        section="data",
        low=1,
    )
    split_seed: int = setting(0, help="seed of the few-shot split", section="data")
    backbone: str = setting("effnet-lite0", help="the feature extractor (nvsm.backbones registry)", section="model")
    dim: int = setting(128, help="feature channels", section="model", low=1)
    n_vertices: int = setting(1000, help="vertices of the neural cuboid", section="model", low=1)
    mesh: str = setting(
        "cuboid",
        help="the neural mesh: cuboid (the paper's) or car (the cuboid moved onto the mean surface of "
        "the dataset's training car models; not the same both ways round)",
        section="model",
        choices=MESH_KINDS,
    )
    epochs: int = setting(
        40,
        help="passes over the labelled images (one step each when shots <= batch_size)",
        section="optimisation",
        low=1,
    )
    batch_size: int = setting(16, help="images per step", section="optimisation", low=1)
    lr: float = setting(3e-4, help="Adam learning rate", section="optimisation", low=0, low_open=True)
    weight_decay: float = setting(1e-4, help="Adam weight decay", section="optimisation", low=0)
    momentum: float = setting(
        0.9, help="moving-average momentum of the vertex features (eq. 8)", section="model", low=0, high=1
    )
    temperature: float = setting(0.07, help="contrastive temperature", section="loss", low=0, low_open=True)
    radius: float = setting(
        48.0,
        help="neighbour-exclusion radius in pixels at full crop scale (scaled with the crops)",
        section="loss",
        low=0,
    )
    clutter_weight: float = setting(5e-3, help="weight of the clutter term", section="loss", low=0)
    bg_weight: float = setting(0.1, help="weight of the background term", section="loss", low=0)
    bg_per_image: int = setting(20, help="background features sampled per image", section="loss", low=1)
    clutter_size: int = setting(2560, help="size of the clutter bank", section="model", low=1)
    flip: bool = setting(
        True, help="mirror training images with probability 0.5 (pose mirrored too)", section="optimisation"
    )
    freeze_stages: int = setting(
        2,
        help="freeze the backbone's stem and first stages (stride 2 and 4 for effnet-lite0); "
        "-1: the whole ImageNet trunk (only the decoder and head train)",
        section="optimisation",
        low=-1,
    )
    trunk_lr_scale: float = setting(
        1.0,
        help="learning rate of the trainable trunk stages relative to lr (the decoder "
        "and head train at lr); below 1 the ImageNet features move less",
        section="optimisation",
        low=0,
        low_open=True,
    )
    channels_last: bool = setting(
        True, help="channels-last memory format (about 1.7x faster convolutions on the CPU)", section="optimisation"
    )
    seed: int = setting(0, help="seed of the model's initialisation and of training", section="optimisation")
    device: str = setting("cpu", help="where to train (cpu, cuda, cuda:0, ...)", section="optimisation")
    amp: bool = setting(True, help="mixed precision on CUDA (ignored on the CPU)", section="optimisation")
    max_minutes: float | None = setting(
        None, help="stop (and save) after this many minutes of training", section="optimisation", low=0, low_open=True
    )
    pretrained: bool = setting(
        True, help="ImageNet weights for the backbone's trunk (off: tests only)", section="model"
    )
    num_workers: int = setting(0, help="data-loading processes", section="optimisation", low=0)

    def __post_init__(self) -> None:
        validate(self)  # every field's type and range, naming the field (nvsm.settings)
