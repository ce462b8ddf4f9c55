"""A benchmark profile (:class:`BenchConfig`, read from YAML) and its runs' keys (:class:`Job`)."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import yaml

from nvsm.baselines.classification import ClassifierConfig
from nvsm.nvsm import NVSMConfig
from nvsm.train import TrainConfig

log = logging.getLogger(__name__)


RESULTS_FORMAT = 1
PROFILE_DIR = Path(__file__).parents[1] / "configs" / "bench"


@dataclass
class BenchConfig:
    """A benchmark profile (see the module docstring)."""

    name: str
    data: str = "data/synth"
    build_data: bool = False
    """Build the default rendered benchmark into ``data`` when it is missing."""
    methods: tuple[str, ...] = ("spec", "nemo", "nvsm")
    categories: tuple[str, ...] = ("car",)
    shots: tuple[int, ...] = (7, 20)
    seeds: tuple[int, ...] = (0,)
    tau: float = 0.9
    parallel: int = 1
    """Runs in this many processes at once (the CPU threads are shared out between them)."""
    device: str = "cpu"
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
    backbone: str = "effnet-lite0"
    train: dict[str, Any] = field(default_factory=dict)
    """:class:`nvsm.train.TrainConfig` fields for NeMo and NVSM (batch size, lr, ...)."""
    nemo: dict[str, Any] = field(default_factory=dict)
    """:class:`nvsm.train.TrainConfig` fields for NeMo's stage 1 (e.g. ``epochs``)."""
    nvsm: dict[str, Any] = field(default_factory=dict)
    """:class:`nvsm.nvsm.NVSMConfig` fields."""
    classifier: dict[str, Any] = field(default_factory=dict)
    """:class:`nvsm.baselines.classification.ClassifierConfig` fields; ``steps`` are per category
    (Gene trains ``steps`` times the number of categories, see :func:`method_configs`)."""
    final_passes: int = 8000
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
            if self.final_passes not in (8000, moved):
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
            if not isinstance(kw, dict):
                raise ValueError(f"{name}: expected a mapping of {cls.__name__} settings, got {kw!r}")
            known = {f.name for f in fields(cls)} - owned
            unknown = sorted(set(kw) - known)
            if unknown:
                raise ValueError(f"{name}: unknown settings {unknown} (known: {sorted(known)})")
            try:
                cls(**({"data": self.data, "category": "car", **kw} if cls is TrainConfig else kw))
            except ValueError as exc:
                raise ValueError(f"{name}: {exc}") from None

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
            shipped = sorted(p.stem for p in PROFILE_DIR.glob("*.yaml"))
            raise ValueError(f"--config: {spec!r} is neither a file nor a shipped profile ({', '.join(shipped)})")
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


@dataclass(frozen=True)
class Job:
    method: str
    category: str  # "all" for gene
    shots: int
    seed: int

    @property
    def key(self) -> str:
        return f"{self.method}/{self.category}/shots{self.shots}_seed{self.seed}"

    @staticmethod
    def from_key(key: str) -> Job:
        """The job of a run key ``method/category/shotsN_seedM``."""
        method, category, rest = key.split("/")
        shots, seed = rest.removeprefix("shots").split("_seed")
        return Job(method, category, int(shots), int(seed))
