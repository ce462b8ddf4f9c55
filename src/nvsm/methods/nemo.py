"""NeMo (render-and-compare on a neural cuboid, :mod:`nvsm.train`) as a method, under the paper's
pseudo-label protocol (:func:`nvsm.baselines.protocol.nemo_with_pseudo_labels`)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from nvsm.configs.train import TrainConfig
from nvsm.io import write_json
from nvsm.methods.base import Evaluation, Method, Task, register_method

if TYPE_CHECKING:  # what runs is imported where it runs: the registry stays torch-free (nvsm --help)
    from nvsm.configs.pose import PoseConfig
    from nvsm.data.format import Split
    from nvsm.model import PoseModel


class PoseModelPredictor:
    """A trained :class:`~nvsm.model.PoseModel` (NeMo, NVSM, anchors) as a predictor."""

    def __init__(self, model: PoseModel, run: Path):
        self.model = model
        self.run = run

    def evaluate(
        self,
        split: Split,
        device: str = "cpu",
        progress: bool = False,
        *,
        records: list | None = None,
        pose_config: PoseConfig | None = None,
        save: bool = True,
    ) -> Evaluation:
        """:func:`nvsm.evaluation.evaluate` on ``records`` of ``split`` (default: all of them) with the
        pose settings ``pose_config`` (default: :class:`~nvsm.pose.PoseConfig`'s); with ``save``
        the result is also written to ``<run>/eval_<split>.json``. :attr:`Evaluation.result` holds it."""
        from nvsm.evaluation import evaluate

        res = evaluate(self.model, split, device=device, progress=progress, records=records, pose_config=pose_config)
        if save:
            write_json(self.run / f"eval_{split.name}.json", res, "evaluation")
        levels = {
            int(lv[1:]): {k: m[k] for k in ("n", "acc_pi_6", "acc_pi_18", "median_error_deg")}
            for lv, m in res.get("by_occlusion", {}).items()  # none for photos with coarse viewpoints only
        }
        return Evaluation(levels, sum(res["seconds_per_image"].values()), res)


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

    def run_configs(self, config) -> dict[str, Any]:
        """NeMo on the labelled images of ``config.train`` alone (``final_passes`` ``None``: no
        pseudo-label stage)."""
        return {"train": config.train, "final_passes": None}

    def fit(
        self, task: Task, configs: dict[str, Any], run: Path, progress: bool = True
    ) -> dict[str, dict[str, Any] | None]:
        """:func:`nvsm.baselines.protocol.nemo_with_pseudo_labels` (the bench's protocol), or with
        ``configs["final_passes"]`` ``None`` :func:`nvsm.train.train` on the labelled images alone
        (``nvsm train``, the demos; no pseudo-labels: ``None``)."""
        from nvsm.baselines.protocol import nemo_with_pseudo_labels
        from nvsm.train import train

        if configs.get("final_passes") is None:
            train(configs["train"], run, progress=progress)
            return {task.categories[0]: None}
        _, stats = nemo_with_pseudo_labels(
            configs["train"], run, tau=task.tau, final_passes=configs["final_passes"], progress=progress
        )
        return {task.categories[0]: stats}

    def load(self, run: Path, configs: dict[str, Any]) -> PoseModelPredictor:
        from nvsm.model import PoseModel

        model, _ = PoseModel.load(run / "model.pt")
        return PoseModelPredictor(model, run)
