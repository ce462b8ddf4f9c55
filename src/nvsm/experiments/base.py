"""What every experiment is made of: typed setting sections checked against their configuration
classes (:func:`check_section`), the runs an experiment trains (:class:`Run`), and how an
experiment's resolved configuration is written into its folder (:func:`write_experiment_config`)."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import yaml

from nvsm.io import json_default, json_text, write_text
from nvsm.methods import Predictor, Task, get_method

__all__ = ["Experiment", "Run", "check_section", "write_experiment_config"]


def check_section(where: str, values: Any, cls: type, owned: Iterable[str] = (), **required: Any) -> None:
    """Check the settings ``values`` (a mapping of some fields of the configuration class ``cls``)
    by building ``cls`` from them over its defaults: names, types and ranges (:mod:`nvsm.settings`).
    ``owned``: fields the experiment sets itself (refused here); ``required``: values for the
    class's required fields that the experiment gives later (the data folder, the category).

    Raises:
        ValueError: naming ``where`` and the setting.
    """
    if not isinstance(values, dict):
        raise ValueError(f"{where}: expected a mapping of {cls.__name__} settings, got {values!r}")
    known = {f.name for f in dataclasses.fields(cls)} - set(owned)
    unknown = sorted(set(values) - known)
    if unknown:
        raise ValueError(f"{where}: unknown settings {unknown} (known: {sorted(known)})")
    try:
        cls(**{**required, **values})
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{where}: {exc}") from None


@dataclass(frozen=True)
class Run:
    """One run of an experiment: its ``folder`` (under the experiment's output folder), the
    registered ``method`` that trains it, what it learns from (``task``) and the configuration
    objects the method's :meth:`~nvsm.methods.Method.fit` takes (``configs``: e.g. ``{"train":
    TrainConfig, "nvsm": NVSMConfig}``)."""

    folder: str
    method: str
    task: Task
    configs: dict[str, Any]

    def fit(self, folder: Path, progress: bool = True) -> dict[str, dict[str, Any] | None]:
        """Train the run into ``folder`` (:meth:`nvsm.methods.Method.fit`); its pseudo-label
        statistics per category."""
        return get_method(self.method).fit(self.task, self.configs, Path(folder), progress=progress)

    def load(self, folder: Path) -> Predictor:
        """The trained predictor in ``folder`` (:meth:`nvsm.methods.Method.load`)."""
        return get_method(self.method).load(Path(folder), self.configs)

    def to_dict(self) -> dict[str, Any]:
        """The run as JSON values: method, task and every setting of its configuration objects."""
        out: dict[str, Any] = {"method": self.method, "task": dataclasses.asdict(self.task)}
        for name, obj in self.configs.items():
            out[name] = dataclasses.asdict(obj) if dataclasses.is_dataclass(obj) else obj
        return json.loads(json_text(out, default=json_default))


class Experiment:
    """Base of the experiments' typed configurations (:class:`~nvsm.experiments.bench.BenchConfig`,
    :class:`~nvsm.experiments.demo.DemoProfile`, :class:`~nvsm.experiments.demo_real.RealDemoProfile`):
    a dataclass with a ``name``, whose :attr:`kind` is the command that runs it."""

    kind: ClassVar[str] = ""
    name: str

    def to_dict(self) -> dict[str, Any]:
        """Every setting (JSON values)."""
        return json.loads(json_text(dataclasses.asdict(self), default=json_default))  # type: ignore[call-overload]


def write_experiment_config(
    out: Path, experiment: Experiment, runs: dict[str, Any] | None = None, **context: Any
) -> Path:
    """Write ``out/config.yaml`` at an experiment's start: its kind and name, every setting of its
    profile, what the command gave (``context``: data folder, seed, ...) and, where known, each
    run's resolved configuration (``runs``: folder -> :meth:`Run.to_dict`)."""
    doc: dict[str, Any] = {"experiment": f"{experiment.kind}/{experiment.name}", **context}
    doc["profile"] = experiment.to_dict()
    if runs:
        doc["runs"] = runs
    doc = json.loads(json_text(doc, default=json_default))
    Path(out).mkdir(parents=True, exist_ok=True)
    return write_text(Path(out) / "config.yaml", yaml.safe_dump(doc, sort_keys=False), "experiment configuration")
