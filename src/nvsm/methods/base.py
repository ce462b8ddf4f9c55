"""The method interface and its registry (see ``docs/adding-a-method.md``).

A *method* turns a few labelled images of a category (plus, for the semi-supervised ones, the
rest of the training split without labels) into a pose predictor. The benchmark (:mod:`nvsm.bench`)
and ``nvsm train`` know methods only through this interface, so a new method is one module with a
:class:`Method` subclass registered with :func:`register_method`.

A method declares

* ``name`` (the key in profiles, run folders and results), ``title`` (its row in the tables) and
  ``colour`` (its line in the plots);
* ``config_classes``: the configuration sections it reads (``{"train": TrainConfig, ...}``), and
  ``sections``: the profile settings its results depend on (a finished run made with other values
  is stale, :func:`nvsm.bench.stale_runs`);
* ``pools_categories``: ``True`` when one model serves every category of a profile (Gene);
* ``pose_model``: ``True`` when a run folder's ``model.pt`` holds a :class:`~nvsm.model.PoseModel`,
  so :func:`nvsm.load_run` (``nvsm eval``, ``nvsm predict``) loads it (:func:`pose_model_methods`);

and implements

* :meth:`Method.configs` -- the configuration objects of one run from a bench profile;
* :meth:`Method.fit` -- train into a run folder (resuming what a previous call left), returning
  pseudo-label statistics per category;
* :meth:`Method.load` -- the trained predictor of a run folder, whose :meth:`Predictor.evaluate`
  gives the metrics per occlusion level of a test split;

and, when ``nvsm train`` (and the demos, :mod:`nvsm.experiments`) can train it from a run file
(``options_class``: its own settings section, or ``None``), :meth:`Method.run_configs` -- the
objects :meth:`Method.fit` takes, from a :class:`nvsm.config.RunConfig`. :meth:`Method.train` (one
run of ``nvsm train``) is then :meth:`Method.fit` of those: one training path for the benchmark,
the demos and ``nvsm train``.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, Protocol

from nvsm.configs.nvsm import DEFAULT_TAU
from nvsm.io import json_text

if TYPE_CHECKING:  # the registry imports no torch (nor numpy): nvsm train --help lists the methods
    from nvsm.data.format import Split

__all__ = [
    "Evaluation",
    "Method",
    "Predictor",
    "Task",
    "get_method",
    "list_methods",
    "pool_methods",
    "pose_model_methods",
    "register_method",
    "trainable_methods",
]


@dataclass(frozen=True)
class Task:
    """What one run learns from: ``data`` (a dataset folder), its ``categories`` (one, or all of a
    profile's for a method that pools them), ``shots`` labelled images per category (drawn with
    ``seed``, :func:`nvsm.data.splits.select_records`; ``None``: every one; the rest of each training
    split is the unlabelled pool), ``tau``, the pseudo-label threshold, and ``unlabelled``, another
    dataset whose ``<category>/<unlabelled_split>`` is the unlabelled pool instead (NVSM's only)."""

    data: str
    categories: tuple[str, ...]
    shots: int | None
    seed: int
    tau: float = DEFAULT_TAU
    unlabelled: str | None = None
    unlabelled_split: str = "train"


@dataclass
class Evaluation:
    """A predictor's test metrics: ``levels`` maps each occlusion level to ``{"n", "acc_pi_6",
    "acc_pi_18", "median_error_deg"}``; ``seconds_per_image`` is the inference time."""

    levels: dict[int, dict[str, Any]]
    seconds_per_image: float
    result: dict[str, Any] | None = None
    """The whole evaluation where the method has one (a pose model's :func:`nvsm.train.evaluate`
    result: every prediction, by occlusion level, coarse viewpoints), else ``None``."""


class Predictor(Protocol):
    """A trained model as the benchmark uses it."""

    def evaluate(self, split: Split, device: str = "cpu", progress: bool = False) -> Evaluation:
        """Predict every record of ``split`` and score the predictions against its poses."""
        ...


class Method:
    """Base class of a pose-estimation method (see the module docstring)."""

    name: ClassVar[str] = ""
    title: ClassVar[str] = ""
    colour: ClassVar[str] = "#7f7f7f"
    config_classes: ClassVar[dict[str, type]] = {}
    sections: ClassVar[tuple[str, ...]] = ()
    pools_categories: ClassVar[bool] = False
    pose_model: ClassVar[bool] = False
    """``True`` when a run's ``model.pt`` is a :class:`~nvsm.model.PoseModel` (:func:`nvsm.load_run` loads it)."""
    options_class: ClassVar[type | None] = None
    """The method's own settings (a section of a run file named after the method), or ``None``."""
    takes_pool: ClassVar[bool] = False
    """``True`` when a run file may name another dataset as the unlabelled pool (``pool`` section)."""
    model_file: ClassVar[str] = "model.pt"
    """The file of a run folder that holds the final model: its presence marks the run finished
    (:func:`nvsm.api.train_run` leaves a run whose model file it did not write as it was)."""

    def configs(self, profile: Any, category: str, shots: int, seed: int) -> dict[str, Any]:
        """The configuration objects (one per section of :attr:`config_classes`) of the run for
        ``category`` (``"all"`` when :attr:`pools_categories`), ``shots`` and ``seed`` of the bench
        profile ``profile`` (a :class:`nvsm.bench.BenchConfig`): its settings over the defaults."""
        raise NotImplementedError

    def settings(self, profile: Any) -> dict[str, Any]:
        """The profile settings this method's results depend on (its :attr:`sections`), as JSON
        values: what every finished run records (:func:`nvsm.bench.stale_runs` compares them)."""
        d = json.loads(json_text(dataclasses.asdict(profile)))
        return {k: d[k] for k in self.sections}

    def fit(
        self, task: Task, configs: dict[str, Any], run: Path, progress: bool = True
    ) -> dict[str, dict[str, Any] | None]:
        """Train into the run folder ``run`` (resuming what an earlier call left there).

        Returns:
            Pseudo-label statistics per category (``None`` for a category without any).
        """
        raise NotImplementedError

    def load(self, run: Path, configs: dict[str, Any]) -> Predictor:
        """The trained predictor in ``run``."""
        raise NotImplementedError

    def run_configs(self, config: Any) -> dict[str, Any]:
        """The configuration objects :meth:`fit` takes (one per section of :attr:`config_classes`)
        for the run file ``config`` (a :class:`nvsm.config.RunConfig`). Implemented by the methods
        that ``nvsm train`` and the demos train (:func:`trainable_methods`).

        Raises:
            ValueError: the method is not trained from a run file (a benchmark baseline).
        """
        raise ValueError(
            f"method: {self.name!r} is not trained with `nvsm train` (it runs in `nvsm bench`); "
            f"`nvsm train` trains {trainable_methods()}"
        )

    def task(self, config: Any) -> Task:
        """The :class:`Task` of the run file ``config``: its data, category, budget and split seed,
        and its unlabelled pool.

        Raises:
            ValueError: ``config`` names an unlabelled pool and the method takes none.
        """
        pool = config.pool or {}
        if pool.get("unlabelled") is not None and not self.takes_pool:
            raise ValueError(
                f"--unlabelled: method {self.name} takes no unlabelled pool (the methods that do: {pool_methods()})"
            )
        tr = config.train
        return Task(
            str(tr.data),
            (tr.category,),
            tr.shots,
            tr.split_seed,
            unlabelled=None if pool.get("unlabelled") is None else str(pool["unlabelled"]),
            unlabelled_split=pool.get("unlabelled_split", "train"),
        )

    def train(self, config: Any, out: str | Path, progress: bool = True) -> Path:
        """Train one run (``nvsm train``) from ``config`` (a :class:`nvsm.config.RunConfig`) into
        the run folder ``out``: :meth:`fit` of :meth:`task` and :meth:`run_configs`; returns the folder.

        Raises:
            ValueError: the method is not trained on its own (a benchmark baseline), or takes no pool.
        """
        configs = self.run_configs(config)
        self.fit(self.task(config), configs, Path(out), progress=progress)
        return Path(out)


_REGISTRY: dict[str, Method] = {}


def register_method(name: str) -> Callable[[type[Method]], type[Method]]:
    """Class decorator registering a :class:`Method` subclass under ``name`` (its ``name`` is set).

    Raises:
        ValueError: ``name`` empty or already registered.
    """
    if not isinstance(name, str) or not name or "/" in name:
        raise ValueError(f"method name must be a non-empty string without '/', got {name!r}")

    def decorator(cls: type[Method]) -> type[Method]:
        if name in _REGISTRY:
            raise ValueError(f"method {name!r} is already registered")
        cls.name = name
        cls.title = cls.title or name
        _REGISTRY[name] = cls()
        return cls

    return decorator


def list_methods() -> list[str]:
    """The registered methods' names, in registration order (the tables' row order)."""
    return list(_REGISTRY)


def pool_methods() -> list[str]:
    """The registered methods that take another dataset as their unlabelled pool
    (:attr:`Method.takes_pool`: ``pool:`` in a run file, ``nvsm train --unlabelled``)."""
    return [m for m, obj in _REGISTRY.items() if obj.takes_pool]


def trainable_methods() -> list[str]:
    """The registered methods that ``nvsm train`` trains (those implementing :meth:`Method.run_configs`,
    or :meth:`Method.train` itself)."""
    return [
        m
        for m, obj in _REGISTRY.items()
        if type(obj).run_configs is not Method.run_configs or type(obj).train is not Method.train
    ]


def pose_model_methods() -> list[str]:
    """The registered methods whose runs :func:`nvsm.load_run` loads (:attr:`Method.pose_model`)."""
    return [m for m, obj in _REGISTRY.items() if obj.pose_model]


def get_method(name: str) -> Method:
    """The registered method ``name``.

    Raises:
        ValueError: unknown ``name`` (the message lists the known ones).
    """
    if name not in _REGISTRY:
        raise ValueError(f"unknown method {name!r} (known: {list_methods()})")
    return _REGISTRY[name]
