"""The ``anchors`` method: no training; ImageNet trunk features and mesh features averaged over the
labelled images (NVSM's eq. 7, :func:`nvsm.nvsm.fit_anchors`), then render-and-compare as NeMo."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from nvsm.configs.train import TrainConfig
from nvsm.methods.base import Method, Task, register_method
from nvsm.methods.nemo import PoseModelPredictor, train_config


@register_method("anchors")
class Anchors(Method):
    """ImageNet features + mesh features from the labelled images, without any training."""

    title = "ImageNet + anchors"
    colour = "#8c564b"
    config_classes = {"train": TrainConfig}
    sections = ("data", "backbone", "train")
    pose_model = True

    def configs(self, profile, category: str, shots: int, seed: int) -> dict[str, Any]:
        return {"train": train_config(profile, "anchors", category, shots, seed)}

    def run_configs(self, config) -> dict[str, Any]:
        """``config.train``'s labelled images (``--shots all``: every one)."""
        return {"train": config.train}

    def fit(
        self, task: Task, configs: dict[str, Any], run: Path, progress: bool = True
    ) -> dict[str, dict[str, Any] | None]:
        """:func:`nvsm.nvsm.fit_anchors` (no training, so nothing to resume: it is made afresh; no
        pseudo-labels: ``None``).

        Raises:
            RuntimeError: launched by torchrun with more than one process.
        """
        from nvsm import dist
        from nvsm.nvsm import fit_anchors  # torch: where it runs (the registry stays torch-free)

        dist.require_one_process("--method anchors")  # no training to spread: one process
        fit_anchors(configs["train"], run, progress=progress)
        return {task.categories[0]: None}

    def load(self, run: Path, configs: dict[str, Any]) -> PoseModelPredictor:
        from nvsm.model import PoseModel

        model, _ = PoseModel.load(run / "model.pt")
        return PoseModelPredictor(model, run)
