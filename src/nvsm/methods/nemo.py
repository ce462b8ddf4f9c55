"""NeMo (render-and-compare on a neural cuboid, :mod:`nvsm.train`) as a method, under the paper's
pseudo-label protocol (:func:`nvsm.baselines.protocol.nemo_with_pseudo_labels`)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from nvsm.baselines.protocol import nemo_with_pseudo_labels
from nvsm.data.format import Split
from nvsm.evaluation import evaluate
from nvsm.io import write_json
from nvsm.methods.base import Evaluation, Method, Task, register_method
from nvsm.model import PoseModel
from nvsm.train import TrainConfig, train


class PoseModelPredictor:
    """A trained :class:`~nvsm.model.PoseModel` (NeMo, NVSM) as a predictor; its evaluation
    (:func:`nvsm.train.evaluate`) is also written to ``<run>/eval_<split>.json``."""

    def __init__(self, model: PoseModel, run: Path):
        self.model = model
        self.run = run

    def evaluate(self, split: Split, device: str = "cpu", progress: bool = False) -> Evaluation:
        res = evaluate(self.model, split, device=device, progress=progress)
        write_json(self.run / f"eval_{split.name}.json", res, "evaluation")
        levels = {
            int(lv[1:]): {k: m[k] for k in ("n", "acc_pi_6", "acc_pi_18", "median_error_deg")}
            for lv, m in res["by_occlusion"].items()
        }
        return Evaluation(levels, sum(res["seconds_per_image"].values()))


def train_config(profile, method: str, category: str, shots: int, seed: int, **extra: Any) -> TrainConfig:
    """The :class:`~nvsm.train.TrainConfig` of a NeMo or NVSM bench run: the profile's ``train``
    section (and ``extra``) over the library defaults, with the job's category, budget and seed."""
    return TrainConfig(
        data=profile.data,
        category=category,
        method=method,
        shots=shots,
        split_seed=seed,
        seed=seed,
        **{"backbone": profile.backbone, "device": profile.device, **profile.train, **extra},
    )


@register_method("nemo")
class NeMo(Method):
    """NeMo trained on the labelled images, then again on them plus its confident predictions of the
    unlabelled pool (the baselines' protocol)."""

    title = "NeMo (+PL)"
    colour = "#1f77b4"
    config_classes = {"train": TrainConfig}
    sections = ("data", "tau", "backbone", "train", "nemo")
    pose_model = True

    def configs(self, profile, category: str, shots: int, seed: int) -> dict[str, Any]:
        """``{"train": TrainConfig}`` of stage 1 (the profile's ``nemo`` section over its ``train``),
        and ``final_passes``, the image passes of the final training (the profile's)."""
        return {
            "train": train_config(profile, "nemo", category, shots, seed, **profile.nemo),
            "final_passes": profile.final_passes,
        }

    def settings(self, profile) -> dict[str, Any]:
        """As :meth:`Method.settings`, with the profile's ``final_passes`` recorded inside ``nemo``,
        where results recorded before it had a field of its own hold it."""
        out = super().settings(profile)
        out["nemo"] = {**out["nemo"], "final_passes": profile.final_passes}
        return out

    def fit(
        self, task: Task, configs: dict[str, Any], run: Path, progress: bool = True
    ) -> dict[str, dict[str, Any] | None]:
        _, stats = nemo_with_pseudo_labels(
            configs["train"], run, tau=task.tau, final_passes=configs["final_passes"], progress=progress
        )
        return {task.categories[0]: stats}

    def load(self, run: Path, configs: dict[str, Any]) -> PoseModelPredictor:
        model, _ = PoseModel.load(run / "model.pt")
        return PoseModelPredictor(model, run)

    def train(self, config, out: str | Path, progress: bool = True) -> Path:
        """NeMo on the labelled images of ``config.train`` (:func:`nvsm.train.train`; no pseudo-labels).

        Raises:
            ValueError: ``config`` names an unlabelled pool (NVSM's only).
        """
        if config.pool.get("unlabelled") is not None:
            raise ValueError("--unlabelled: an unlabelled pool is for --method nvsm only")
        return train(config.train, out, progress=progress)
