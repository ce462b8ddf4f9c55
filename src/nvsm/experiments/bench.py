"""A benchmark profile (:class:`BenchConfig`): ``nvsm bench``'s experiment, read from YAML (shipped
profiles in ``nvsm/configs/bench/``, :data:`PROFILE_DIR`)."""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, ClassVar

import yaml

from nvsm.baselines.classification import ClassifierConfig
from nvsm.baselines.protocol import FINAL_PASSES
from nvsm.configs.synth import RENDERED_DATA
from nvsm.experiments.base import Experiment, check_section
from nvsm.methods.base import DEFAULT_TAU
from nvsm.nvsm import NVSMConfig
from nvsm.settings import defaults_of
from nvsm.train import TrainConfig

__all__ = ["FINAL_PASSES", "PROFILE_DIR", "BenchConfig", "shipped_profiles"]

PROFILE_DIR = Path(__file__).parents[1] / "configs" / "bench"
_TRAIN_DEFAULTS = defaults_of(TrainConfig)


def shipped_profiles() -> list[str]:
    """The names of the profiles shipped in :data:`PROFILE_DIR`."""
    return sorted(p.stem for p in PROFILE_DIR.glob("*.yaml"))


@dataclass
class BenchConfig(Experiment):
    """A benchmark profile (:mod:`nvsm.bench`): which methods, categories, budgets and seeds, and
    each method's settings over the library defaults (sections checked against their classes).

    The method sections (``train``, ``nemo``, ``nvsm``, ``classifier``) are sparse overrides: the
    settings the profile names, as the YAML file names them, checked when the profile is made by
    building their typed class over its defaults (:func:`~nvsm.experiments.base.check_section`:
    names, types, ranges). The typed objects are the runs' (:func:`nvsm.bench.plan.method_configs`:
    one :class:`~nvsm.train.TrainConfig`, :class:`~nvsm.nvsm.NVSMConfig` or
    :class:`~nvsm.baselines.classification.ClassifierConfig` per run, every setting resolved), and
    that is the shape on purpose, because a finished run records both, and ``--rerun-stale``
    (:func:`nvsm.bench.plan.stale_runs`) tells them apart:

    * ``settings``, the profile's sections as written: a run is stale when the profile changed;
    * ``resolved``, every setting of the run's typed objects: a run is stale when a library default
      it used changed, while a setting added to the library since the run, at its default, is no
      change.

    A section stored as a whole typed object would record every default as if the profile had
    chosen it: a changed library default would read as a profile change, and every new setting
    would make every finished run stale.
    """

    kind: ClassVar[str] = "bench"

    name: str
    data: str = RENDERED_DATA
    build_data: bool = False
    """Build the default rendered benchmark into ``data`` when it is missing."""
    methods: tuple[str, ...] = ("spec", "nemo", "nvsm")
    categories: tuple[str, ...] = ("car",)
    shots: tuple[int, ...] = (7, 20)
    seeds: tuple[int, ...] = (0,)
    tau: float = DEFAULT_TAU
    """The pseudo-label threshold of every method (default :attr:`nvsm.nvsm.NVSMConfig.tau`'s)."""
    parallel: int = 1
    """Runs in this many processes at once (the CPU threads are shared out between them)."""
    device: str = _TRAIN_DEFAULTS["device"]
    devices: tuple[int, ...] | None = None
    """GPUs (numbers among the visible ones, as in ``cuda:K``) to spread the runs over, one run per GPU
    at a time (``parallel`` per GPU), each worker process seeing only its own GPU
    (:mod:`nvsm.bench.launch`). Default: every visible GPU when ``device`` is ``cuda``; on the CPU
    none (runs share the threads, ``parallel``)."""
    executor: str = "pool"
    """Where runs run (:data:`nvsm.bench.launch.EXECUTORS`): ``pool`` (processes of this machine),
    ``submitit`` (one SLURM job per run, through submitit, with the ``slurm`` settings) or ``local``
    (submitit's local executor: the same jobs as subprocesses of this machine)."""
    slurm: dict[str, Any] = field(default_factory=dict)
    """SLURM job settings for ``executor: submitit`` (:data:`nvsm.bench.launch.SLURM_SETTINGS`):
    ``partition``, ``time`` (minutes), ``gpus_per_node``, ``cpus_per_task``, ``mem_gb``, ``account``,
    ``qos``, ``constraint``, ``setup`` (shell lines before each job) and ``max_jobs`` (queued at once)."""
    backbone: str = _TRAIN_DEFAULTS["backbone"]
    train: dict[str, Any] = field(default_factory=dict)
    """:class:`nvsm.train.TrainConfig` fields for NeMo and NVSM (batch size, lr, ...)."""
    nemo: dict[str, Any] = field(default_factory=dict)
    """:class:`nvsm.train.TrainConfig` fields for NeMo's stage 1 (e.g. ``epochs``)."""
    nvsm: dict[str, Any] = field(default_factory=dict)
    """:class:`nvsm.nvsm.NVSMConfig` fields."""
    classifier: dict[str, Any] = field(default_factory=dict)
    """:class:`nvsm.baselines.classification.ClassifierConfig` fields; ``steps`` are per category
    (Gene trains ``steps`` times the number of categories, see :func:`method_configs`)."""
    final_passes: int = FINAL_PASSES
    """Image passes of NeMo's final training under the pseudo-label protocol
    (:func:`nvsm.baselines.protocol.nemo_with_pseudo_labels`). Profiles from before it had a field of
    its own give it inside ``nemo``; :meth:`__post_init__` moves it here."""
    out: str | None = None
    """Output folder (default ``runs/bench/<name>``)."""

    def __post_init__(self) -> None:
        """Check every section's settings against its typed configuration class (names, types and
        ranges, :mod:`nvsm.settings`), so a wrong profile fails when it is read.

        Raises:
            ValueError: naming the section and the setting.
        """
        if "final_passes" in self.nemo:  # the old place: nemo: {final_passes: N}
            nemo = dict(self.nemo)
            moved = nemo.pop("final_passes")
            if self.final_passes not in (FINAL_PASSES, moved):
                raise ValueError(f"final_passes: given twice ({self.final_passes} and nemo.final_passes {moved})")
            self.nemo, self.final_passes = nemo, moved
        if isinstance(self.final_passes, bool) or not isinstance(self.final_passes, int) or self.final_passes < 1:
            raise ValueError(f"final_passes: must be a whole number >= 1, got {self.final_passes!r}")
        job_owned = {"data", "category", "method", "shots", "split_seed", "seed"}  # set per run by the bench
        sections = (
            ("train", self.train, TrainConfig, job_owned),
            ("nemo", self.nemo, TrainConfig, job_owned),
            ("nvsm", self.nvsm, NVSMConfig, set()),
            ("classifier", self.classifier, ClassifierConfig, {"seed"}),
        )
        for name, kw, cls, owned in sections:
            required = {"data": self.data, "category": "car"} if cls is TrainConfig else {}
            check_section(name, kw, cls, owned, **required)

    @staticmethod
    def load(spec: str) -> BenchConfig:
        """A shipped profile name or a YAML path.

        Raises:
            ValueError: unknown profile, unreadable YAML, unknown keys.
        """
        path = Path(spec)
        if not path.exists():
            path = PROFILE_DIR / f"{spec}.yaml"
        if not path.exists():
            raise ValueError(
                f"--config: {spec!r} is neither a file nor a shipped profile ({', '.join(shipped_profiles())})"
            )
        try:
            raw = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError as exc:
            raise ValueError(f"{path}: not valid YAML ({exc})") from exc
        known = {f.name for f in fields(BenchConfig)}
        unknown = sorted(set(raw) - known)
        if unknown:
            raise ValueError(f"{path}: unknown keys {unknown} (known: {sorted(known)})")
        raw.setdefault("name", path.stem)
        if isinstance(raw.get("devices"), (int, list)):
            raw["devices"] = tuple(raw["devices"]) if isinstance(raw["devices"], list) else (raw["devices"],)
        for k in ("methods", "categories", "shots", "seeds"):
            if k in raw:
                raw[k] = tuple(raw[k]) if isinstance(raw[k], (list, tuple)) else (raw[k],)
        return BenchConfig(**raw)

    @property
    def out_dir(self) -> Path:
        return Path(self.out) if self.out else Path("runs/bench") / self.name
