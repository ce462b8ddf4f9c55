"""The classification baselines as methods: ``spec`` (one classifier per category) and ``gene`` (one
for all the profile's categories), both under the pseudo-label protocol
(:func:`nvsm.baselines.protocol.classifier_with_pseudo_labels`)."""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from nvsm.configs.classifier import ClassifierConfig
from nvsm.methods.base import Evaluation, Method, Task, register_method

if TYPE_CHECKING:  # what runs is imported where it runs: the registry stays torch-free (nvsm --help)
    import torch

    from nvsm.baselines.classification import PoseClassifier
    from nvsm.data.format import Split


def metrics_by_level(records, errors: torch.Tensor) -> dict[int, dict[str, Any]]:
    """:func:`nvsm.geometry.pose_metrics` of ``errors (N,)`` per occlusion level of ``records``."""
    import torch

    from nvsm.geometry import pose_metrics

    out = {}
    for lv in sorted({r.occlusion_level for r in records}):
        m = torch.tensor([r.occlusion_level == lv for r in records])
        out[lv] = pose_metrics(errors[m]).to_dict()
    return out


class ClassifierPredictor:
    """A trained :class:`~nvsm.baselines.classification.PoseClassifier` as a predictor."""

    def __init__(self, model: PoseClassifier):
        self.model = model

    def evaluate(self, split: Split, device: str = "cpu", progress: bool = False) -> Evaluation:
        import torch

        from nvsm.baselines.classification import predict_records
        from nvsm.geometry import pose_error

        t1 = time.perf_counter()
        poses, _ = predict_records(self.model, split, split.records)
        inf = (time.perf_counter() - t1) / max(1, len(split.records))
        err = pose_error(poses.double(), torch.tensor([r.pose for r in split.records], dtype=torch.float64))
        return Evaluation(metrics_by_level(split.records, err), inf)


class _Classifier(Method):
    config_classes = {"classifier": ClassifierConfig}
    sections = ("data", "tau", "backbone", "classifier")
    model_file = "classifier.pt"

    def configs(self, profile, category: str, shots: int, seed: int) -> dict[str, Any]:
        return {
            "classifier": ClassifierConfig(
                **{"backbone": profile.backbone, "device": profile.device, **profile.classifier, "seed": seed}
            )
        }

    def fit(
        self, task: Task, configs: dict[str, Any], run: Path, progress: bool = True
    ) -> dict[str, dict[str, Any] | None]:
        from nvsm import dist
        from nvsm.baselines.protocol import classifier_with_pseudo_labels

        dist.require_one_process(f"the {self.name} classifier")
        _, stats = classifier_with_pseudo_labels(
            configs["classifier"],
            task.data,
            list(task.categories),
            task.shots,
            task.seed,
            run,
            tau=task.tau,
            progress=progress,
        )
        return {c: stats.get(c) for c in task.categories}

    def load(self, run: Path, configs: dict[str, Any]) -> ClassifierPredictor:
        from nvsm.baselines.classification import PoseClassifier

        return ClassifierPredictor(PoseClassifier.load(run / self.model_file).to(configs["classifier"].device))


@register_method("spec")
class Spec(_Classifier):
    """Res50-Spec: one pose classifier per category (:mod:`nvsm.baselines.classification`)."""

    title = "Spec (+PL)"
    colour = "#ff7f0e"


@register_method("gene")
class Gene(_Classifier):
    """Res50-Gene: one pose classifier for all of a profile's categories.

    The profile's ``classifier.steps`` are per category: Gene, one classifier over the profile's k
    categories (k times the images), trains ``k * steps`` steps in each stage, the steps of the k Spec
    classifiers together, so that both see each labelled image about as often (with Spec's steps
    Gene underfitted: at 50 labels its training loss ended at 1.7 against Spec's 0.35-0.55)."""

    title = "Gene (+PL)"
    colour = "#9467bd"
    pools_categories = True

    def configs(self, profile, category: str, shots: int, seed: int) -> dict[str, Any]:
        ccfg = super().configs(profile, category, shots, seed)["classifier"]
        return {"classifier": replace(ccfg, steps=ccfg.steps * len(profile.categories))}
