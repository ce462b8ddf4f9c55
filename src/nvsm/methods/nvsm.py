"""NVSM (neural view synthesis and matching, :mod:`nvsm.nvsm`) as a method: its own EM over the
unlabelled pool instead of the baselines' protocol."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from nvsm.configs.nvsm import NVSMConfig
from nvsm.configs.train import TrainConfig
from nvsm.io import read_jsonl
from nvsm.methods.base import Method, Task, register_method
from nvsm.methods.nemo import PoseModelPredictor, train_config


@register_method("nvsm")
class NVSM(Method):
    """NVSM: pseudo-labels from synthesized views matched against the unlabelled pool, EM rounds."""

    title = "NVSM"
    colour = "#2ca02c"
    config_classes = {"train": TrainConfig, "nvsm": NVSMConfig}
    sections = ("data", "tau", "backbone", "train", "nvsm")
    options_class = NVSMConfig
    takes_pool = True
    pose_model = True

    def configs(self, profile, category: str, shots: int, seed: int) -> dict[str, Any]:
        return {
            "train": train_config(profile, "nvsm", category, shots, seed),
            "nvsm": NVSMConfig(**{"tau": profile.tau, **profile.nvsm}),
        }

    def fit(
        self, task: Task, configs: dict[str, Any], run: Path, progress: bool = True
    ) -> dict[str, dict[str, Any] | None]:
        """:func:`nvsm.nvsm.train_nvsm` (with the task's unlabelled pool; under ``torchrun``,
        data-parallel: docs/distributed.md); the statistics are its last round's (``em_log.jsonl``)."""
        from nvsm.nvsm import train_nvsm  # torch: where it runs (the registry stays torch-free)

        train_nvsm(
            configs["train"],
            configs["nvsm"],
            run,
            progress=progress,
            unlabelled=task.unlabelled,
            unlabelled_split=task.unlabelled_split,
        )
        rows = read_jsonl(run / "em_log.jsonl")
        last = rows[-1] if rows else {}
        stats = {
            "rounds": len(rows),
            "n_pseudo": last.get("n_pseudo", 0),
            "pool": last.get("pool"),
            "pseudo_acc_pi_6": last.get("pseudo_acc_pi_6"),
            "pseudo_median_error_deg": last.get("pseudo_median_error_deg"),
        }
        return {task.categories[0]: stats}

    def load(self, run: Path, configs: dict[str, Any]) -> PoseModelPredictor:
        from nvsm.model import PoseModel

        model, _ = PoseModel.load(run / "model.pt")
        return PoseModelPredictor(model, run)

    def run_configs(self, config) -> dict[str, Any]:
        """``config``'s training and NVSM settings (the defaults without an ``nvsm`` section)."""
        return {"train": config.train, "nvsm": config.options or NVSMConfig()}
