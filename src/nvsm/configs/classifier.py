"""Settings of the classification baselines (:class:`ClassifierConfig`; torch-free, as every module
of :mod:`nvsm.configs`).

:class:`ClassifierConfig` and :func:`n_bins` are also importable from
:mod:`nvsm.baselines.classification`, where the classifiers train.
"""

from __future__ import annotations

from dataclasses import dataclass

from nvsm.settings import setting, validate

__all__ = ["ClassifierConfig", "n_bins"]


@dataclass
class ClassifierConfig:
    """Settings of a classification baseline (saved in its run folder)."""

    backbone: str = setting(
        "effnet-lite0", help="the trunk (any registered backbone, nvsm.backbones)", section="classifier"
    )
    bin_deg: float = setting(
        15.0,
        help="bin width of azimuth, elevation and theta, degrees (divides 180)",
        section="classifier",
        low=0,
        low_open=True,
    )
    steps: int = setting(300, help="training steps", section="classifier", low=1)
    batch_size: int = setting(16, help="images per step", section="classifier", low=1)
    lr: float = setting(1e-4, help="Adam learning rate", section="classifier", low=0, low_open=True)
    weight_decay: float = setting(1e-4, help="Adam weight decay", section="classifier", low=0)
    flip: bool = setting(True, help="mirror training images with probability 0.5", section="classifier")
    seed: int = setting(0, help="seed of initialisation and training", section="classifier")
    device: str = setting("cpu", help="where to train", section="classifier")
    pretrained: bool = setting(True, help="ImageNet weights for the trunk (off: tests only)", section="classifier")

    def __post_init__(self) -> None:
        validate(self)
        n_bins(self.bin_deg)  # ValueError unless it divides 180


def n_bins(bin_deg: float) -> tuple[int, int, int]:
    """Bins of azimuth (over 360 degrees), elevation and theta (over 180 degrees each)."""
    if bin_deg <= 0 or 360.0 % bin_deg or 180.0 % bin_deg:
        raise ValueError(f"bin_deg: must divide 180, got {bin_deg}")
    return int(360 / bin_deg), int(180 / bin_deg), int(180 / bin_deg)
