"""``nvsm bench``: the paper's experiments as one command (tables 1 and 2 of section 4).

A profile (YAML; ``small``, ``default``, ``paper-pascal3d`` and ``paper-kitti`` ship in
``nvsm/configs/bench/``, or pass a path) names the dataset, the methods, categories, label budgets
and seeds. Every (method, category, budget, seed) is one run in ``<out>/runs/...``, evaluated on the
test split at every occlusion level; ``<out>/results.json`` holds one record per run and level::

    {"method", "category", "shots", "seed", "occlusion_level", "status", "acc_pi_6", "acc_pi_18",
     "median_error_deg", "n", "train_seconds", "inference_seconds_per_image", "pseudo": {...},
     "machine", "nvsm_version"}

plus ``tables.md`` (laid out like the paper's tables: mean over categories at L0 per budget, per
category, and accuracy per occlusion level; and NVSM's lead over each baseline with its standard
error, :func:`nvsm_lead`) and plots (accuracy against label budget, accuracy
against occlusion level). Methods:

* ``spec`` / ``gene``: the classification baselines (:mod:`nvsm.baselines.classification`), each
  with the pseudo-label protocol (:mod:`nvsm.baselines.protocol`); ``gene`` trains one model per
  budget and seed over all the profile's categories, for as many steps as the Spec classifiers
  together (:func:`method_configs`);
* ``nemo``: NeMo with the same protocol;
* ``nvsm``: NVSM's EM (:mod:`nvsm.nvsm`).

Finished runs are skipped on a re-run; a failing run is recorded with ``status: failed`` and the
rest go on. The configuration is checked completely (methods, categories, budgets against the
pools, an existing results file's version) before anything trains, and nothing computed is
overwritten.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import multiprocessing
import threading
import time
import traceback
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import torch
import yaml
from tqdm import tqdm

from nvsm import backbones
from nvsm.baselines.classification import ClassifierConfig
from nvsm.data.format import Dataset
from nvsm.data.synth import SynthConfig, build_synth
from nvsm.demo import machine
from nvsm.io import json_text, run_lock
from nvsm.methods import Task, get_method, list_methods
from nvsm.nvsm import NVSMConfig
from nvsm.report import provenance_lines
from nvsm.train import TrainConfig
from nvsm.version import __version__
from nvsm.viz import save_figure

log = logging.getLogger(__name__)

def settings_by_method() -> dict[str, tuple[str, ...]]:
    """The profile settings each registered method's results depend on (:attr:`nvsm.methods.Method.sections`).
    Every finished run records its own; a profile resumed into a results folder must keep them for the
    runs it keeps (methods, categories, budgets and seeds may grow; ``parallel`` and ``device`` may change)."""
    return {m: get_method(m).sections for m in list_methods()}


RESULTS_FORMAT = 1
PROFILE_DIR = Path(__file__).parent / "configs" / "bench"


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
        sections = (("train", self.train, TrainConfig, job_owned), ("nemo", self.nemo, TrainConfig, job_owned),
                    ("nvsm", self.nvsm, NVSMConfig, set()), ("classifier", self.classifier, ClassifierConfig, {"seed"}))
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
    def load(spec: str) -> "BenchConfig":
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
    def from_key(key: str) -> "Job":
        """The job of a run key ``method/category/shotsN_seedM``."""
        method, category, rest = key.split("/")
        shots, seed = rest.removeprefix("shots").split("_seed")
        return Job(method, category, int(shots), int(seed))


def run_settings(cfg: BenchConfig, method: str) -> dict[str, Any]:
    """The settings a ``method`` run depends on (:meth:`nvsm.methods.Method.settings`), as JSON values."""
    return get_method(method).settings(cfg)


def _legacy_settings(profile: dict[str, Any], method: str) -> dict[str, Any]:
    """A ``method`` run's settings as the profile saved beside it (``config.json``) held them."""
    return {k: profile.get(k) for k in get_method(method).sections}


def config_classes() -> dict[str, type]:
    """The configuration class of each part a run records, over the registered methods
    (:attr:`nvsm.methods.Method.config_classes`): ``train`` (NeMo's and NVSM's
    :class:`~nvsm.train.TrainConfig`), ``nvsm`` (:class:`~nvsm.nvsm.NVSMConfig`) and ``classifier``
    (:class:`~nvsm.baselines.classification.ClassifierConfig`) for the built-in ones."""
    out: dict[str, type] = {}
    for m in list_methods():
        out.update(get_method(m).config_classes)
    return out


def _library_default(part: str, key: str) -> Any:
    """The library default of setting ``key`` of a run's ``part`` (a key of :func:`config_classes`)
    as a JSON value, or a sentinel that equals nothing when it has none."""
    cls = config_classes().get(part)
    for f in dataclasses.fields(cls) if cls else ():
        if f.name == key and f.default is not dataclasses.MISSING:
            return json.loads(json_text(f.default, default=str))
    return object()


def stale_runs(cfg: BenchConfig, res: dict[str, Any]) -> dict[str, str]:
    """Finished runs of ``res`` made with other settings than ``cfg``'s: ``{key: what differs}``.

    A run records its profile settings (:func:`run_settings`) and its resolved configuration
    (:func:`resolved_settings`, which also sees changed library defaults); runs from before that are
    compared with the profile saved beside them (``config.json``)."""
    prev = cfg.out_dir / "config.json"
    legacy = json.loads(prev.read_text()) if prev.exists() else None
    out = {}
    for key, run in res.get("runs", {}).items():
        method = key.split("/", 1)[0]
        if run.get("status") != "ok" or method not in list_methods():
            continue
        then = run.get("settings") or (_legacy_settings(legacy, method) if legacy else None)
        if then is None:
            continue
        now = run_settings(cfg, method)
        diff = [f"{k}: {then.get(k)!r} then, {now[k]!r} now" for k in now if then.get(k) != now[k]]
        if not diff and run.get("resolved"):  # the same profile, but library defaults may have changed
            res_now = resolved_settings(cfg, Job.from_key(key))
            then_r = run["resolved"]
            # a setting added to the library since the run, now at its default, is no change: a new
            # setting's default keeps the behaviour from before it existed
            diff = [f"{name}.{k}: {then_r.get(name, {}).get(k)!r} then, {v!r} now"
                    for name, d in res_now.items() for k, v in d.items()
                    if then_r.get(name, {}).get(k) != v and not (k not in then_r.get(name, {}) and v == _library_default(name, k))]
        if diff:
            out[key] = "; ".join(diff)
    return out


def validate(cfg: BenchConfig, rerun_stale: bool = False) -> list[Job]:
    """Check everything before training; return the jobs.

    Raises:
        ValueError: unknown method, category or budget; a budget the pool cannot hold; ``parallel``
            not a positive integer; the backbone's ImageNet weights do not load (e.g. ``resnet50``
            offline); a results
            file from another version, or finished runs made with other settings
            (:func:`stale_runs`) unless ``rerun_stale``.
    """
    bad = sorted(set(cfg.methods) - set(list_methods()))
    if bad:
        raise ValueError(f"methods: unknown {bad} (known: {list_methods()})")
    if not cfg.methods or not cfg.categories or not cfg.shots or not cfg.seeds:
        raise ValueError("methods, categories, shots and seeds must each name at least one value")
    for s in cfg.shots:
        if isinstance(s, bool) or not isinstance(s, int) or s < 1:
            raise ValueError(f"shots: label budgets must be positive integers, got {s!r}")
    if isinstance(cfg.parallel, bool) or not isinstance(cfg.parallel, int) or cfg.parallel < 1:
        raise ValueError(f"parallel: must be a positive integer (runs at once), got {cfg.parallel!r}")
    # each section's settings were checked against its class when the profile was built (BenchConfig.__post_init__)
    one_per_method = [Job(m, "all" if get_method(m).pools_categories else cfg.categories[0], cfg.shots[0], cfg.seeds[0]) for m in cfg.methods]
    if any(getattr(c, "pretrained", False) for j in one_per_method for c in method_configs(cfg, j).values()):
        try:
            backbones.build_backbone(cfg.backbone, pretrained=True)
        except (RuntimeError, ImportError) as exc:
            raise ValueError(f"backbone: {exc}") from exc
    if Path(cfg.data, "dataset.json").exists():
        ds = Dataset(cfg.data)
        missing = sorted(set(cfg.categories) - set(ds.categories))
        if missing:
            raise ValueError(f"categories: {missing} are not in {cfg.data} (it has {ds.categories})")
        for c in cfg.categories:
            n = len(ds.split(c, "train").records)
            too_big = [s for s in cfg.shots if s >= n]
            if too_big:
                raise ValueError(f"shots: budgets {too_big} leave no unlabelled pool in {c}/train ({n} images)")
    elif not cfg.build_data:
        raise ValueError(f"data: {cfg.data} holds no dataset (no dataset.json): convert PASCAL3D+ or KITTI into it with `nvsm data pascal3d "
                         f"--root ... --out {cfg.data}` or `nvsm data kitti --root ... --out {cfg.data}`, or build the rendered benchmark with "
                         f"`nvsm data synth --out {cfg.data}` (or `build_data: true` in the profile)")
    res = cfg.out_dir / "results.json"
    if res.exists():
        try:
            old = json.loads(res.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"{res}: unreadable results file ({exc}); move it away") from exc
        if not isinstance(old, dict) or old.get("format") != RESULTS_FORMAT:
            raise ValueError(f"{res}: a results file from another nvsm version (format {old.get('format') if isinstance(old, dict) else '?'}, "
                             f"expected {RESULTS_FORMAT}); move it away or choose another out folder; nothing was overwritten")
        stale = stale_runs(cfg, old)
        if stale and not rerun_stale:
            first = next(iter(stale.values()))
            raise ValueError(f"{res}: {len(stale)} finished run(s) ({', '.join(sorted(stale)[:3])}{', ...' if len(stale) > 3 else ''}) were made with other settings "
                             f"({first}); continuing would mix them in one table. Re-run them with --rerun-stale (the old results and run folders are kept "
                             "as superseded), or choose another out folder; nothing was overwritten")
    return plan_jobs(cfg)


def plan_jobs(cfg: BenchConfig) -> list[Job]:
    """The profile's runs in the order they run: seed-major, so a profile run in pieces
    (``max_hours``, or stopped and resumed) finishes whole (seed, budget) blocks, every category
    and method, before the next block starts."""
    jobs = []
    for seed in cfg.seeds:
        for s in cfg.shots:
            for c in cfg.categories:
                jobs += [Job(m, c, s, seed) for m in cfg.methods if not get_method(m).pools_categories]
            jobs += [Job(m, "all", s, seed) for m in cfg.methods if get_method(m).pools_categories]
    return jobs


VOLATILE = ("device", "num_workers", "max_minutes")
"""Resolved settings that do not change a run's results (left out of :func:`resolved_settings`)."""


def method_configs(cfg: BenchConfig, job: Job) -> dict[str, Any]:
    """The configuration objects a job trains with (:meth:`nvsm.methods.Method.configs`): the
    profile's settings over the library's defaults. For the built-in methods:
    ``{"classifier": ClassifierConfig}`` for Spec and Gene (Gene trains the steps of the Spec
    classifiers together, :class:`nvsm.methods.classifiers.Gene`), ``{"train": TrainConfig,
    "final_passes": int}`` for NeMo (its stage 1, and the image passes of its final training), and
    ``{"train": TrainConfig, "nvsm": NVSMConfig}`` for NVSM."""
    return get_method(job.method).configs(cfg, job.category, job.shots, job.seed)


def resolved_settings(cfg: BenchConfig, job: Job) -> dict[str, Any]:
    """:func:`method_configs` as JSON values, without :data:`VOLATILE` fields: what a run records,
    so that a change of a library default is seen on resuming as well as a change of the profile."""
    out = {}
    for name, obj in method_configs(cfg, job).items():
        if dataclasses.is_dataclass(obj):  # plain values (NeMo's final_passes) are profile settings, recorded as such
            out[name] = {k: v for k, v in json.loads(json_text(asdict(obj))).items() if k not in VOLATILE}
    return out


def run_job(cfg: BenchConfig, job: Job, progress: bool = False, seconds_before: float = 0.0) -> list[dict[str, Any]]:
    """Train and evaluate one job; returns its result records (one per category and level).

    ``seconds_before``: time earlier, interrupted calls spent on this run (see :class:`RunClock`),
    counted in the records' ``train_seconds`` (an interrupted call never reached the evaluation)."""
    run = cfg.out_dir / "runs" / job.key
    run.mkdir(parents=True, exist_ok=True)
    ds = Dataset(cfg.data)
    t0 = time.perf_counter()
    method = get_method(job.method)
    cats = tuple(cfg.categories) if method.pools_categories else (job.category,)
    configs = method_configs(cfg, job)
    stats = method.fit(Task(cfg.data, cats, job.shots, job.seed, cfg.tau), configs, run, progress=progress)
    train_s = seconds_before + time.perf_counter() - t0
    predictor = method.load(run, configs)
    recs: list[dict[str, Any]] = []
    base = dict(method=job.method, shots=job.shots, seed=job.seed)
    for c in cats:
        ev = predictor.evaluate(ds.split(c, "test"), device=cfg.device, progress=progress)
        for lv, m in ev.levels.items():
            recs.append({**base, "category": c, "occlusion_level": lv, **m, "train_seconds": train_s,
                         "inference_seconds_per_image": ev.seconds_per_image, "pseudo": stats.get(c)})
    return recs


def _load_results(path: Path) -> dict[str, Any]:
    if path.exists():
        return json.loads(path.read_text())
    return {"format": RESULTS_FORMAT, "nvsm_version": __version__, "runs": {}}


def _save_results(path: Path, res: dict[str, Any]) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json_text(res, indent=1) + "\n")
    tmp.replace(path)


def _worker(cfg_dict: dict[str, Any], job: Job, threads: int, progress: bool) -> dict[str, Any]:
    """Run one job in a worker process with ``threads`` threads; returns its outcome."""
    torch.set_num_threads(max(1, threads))
    return _run_safely(BenchConfig(**cfg_dict), job, progress)


class RunClock:
    """The time one run has taken over every call that worked on it.

    A run stopped part-way (the process killed, Ctrl-C) resumes from its checkpoints in a later call;
    that call alone would count only the rest. The clock keeps ``elapsed.json`` in the run folder
    (``{"seconds": float}``), rewritten every ``every`` seconds while the run goes on, so a killed
    call loses at most that much of its time; the next call starts from it. A run that fails with
    an error removes the file (its record holds that call's time; a re-run counts afresh).

    Use as a context manager; :attr:`before` is the earlier calls' time, :meth:`seconds` the total.
    """

    def __init__(self, path: Path, every: float = 30.0):
        self.path, self.every = Path(path), float(every)
        self.before = float(json.loads(self.path.read_text()).get("seconds", 0.0)) if self.path.exists() else 0.0
        self._t0 = time.perf_counter()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._beat, daemon=True)

    def seconds(self) -> float:
        return self.before + time.perf_counter() - self._t0

    def write(self) -> None:
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json_text({"seconds": round(self.seconds(), 1)}) + "\n")
        tmp.replace(self.path)

    def _beat(self) -> None:
        while not self._stop.wait(self.every):
            self.write()

    def __enter__(self) -> "RunClock":
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._t0 = time.perf_counter()
        self._thread.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self._stop.set()
        self._thread.join()
        self.write()


def _run_safely(cfg: BenchConfig, job: Job, progress: bool) -> dict[str, Any]:
    run_dir = cfg.out_dir / "runs" / job.key
    with RunClock(run_dir / "elapsed.json") as clock:
        try:
            recs = run_job(cfg, job, progress, seconds_before=clock.before)
            status, err = "ok", None
        except Exception as exc:  # one failed run is recorded and the rest go on
            log.error("run %s failed: %s", job.key, exc)
            recs, status, err = [], "failed", "".join(traceback.format_exception_only(type(exc), exc)).strip()
            (run_dir / "error.txt").write_text(traceback.format_exc())
    seconds = clock.seconds()
    if status == "failed":
        clock.path.unlink(missing_ok=True)
        seconds -= clock.before
    if clock.before:
        log.info("run %s: %.1f s in this call, %.1f s in earlier calls", job.key, seconds - clock.before, clock.before)
    return {"status": status, "error": err, "seconds": round(seconds, 1), "records": recs, "machine": machine(), "nvsm_version": __version__,
            "settings": run_settings(cfg, job.method), "resolved": resolved_settings(cfg, job)}


def run_bench(cfg: BenchConfig, progress: bool = True, max_hours: float | None = None, rerun_stale: bool = False,
              rerun: tuple[str, ...] = ()) -> Path:
    """Run (or resume) a profile; returns ``<out>/results.json``.

    With ``max_hours``, no run starts after that many hours (the one under way finishes; every call
    runs at least one): a long profile can be run in pieces, each call continuing where the last stopped. Tables and plots are
    written from whatever has finished, marked as partial. With ``rerun_stale``, finished runs made
    with other settings (:func:`stale_runs`) run again: their old records move to
    ``results.json``'s ``superseded`` list and their run folders to ``<folder>.superseded-<n>``.
    ``rerun`` names runs (``method/category/shotsN_seedS``) to run again in the same way, whatever
    their settings (runs recorded before their resolved configuration was, which :func:`stale_runs`
    cannot judge, or a run in doubt).

    Raises:
        ValueError: a bad profile (see :func:`validate`), ``max_hours`` not positive, a ``rerun``
            key that is not a finished run of the profile, or another ``nvsm bench`` running in the
            same output folder (:func:`nvsm.io.run_lock`).
    """
    if max_hours is not None and not max_hours > 0:
        raise ValueError(f"max_hours: must be positive, got {max_hours}")
    jobs = validate(cfg, rerun_stale=rerun_stale)
    out = cfg.out_dir
    if rerun:
        done = _load_results(out / "results.json")["runs"] if (out / "results.json").exists() else {}
        planned = {j.key for j in jobs}
        bad = [k for k in rerun if k not in planned or done.get(k, {}).get("status") != "ok"]
        if bad:
            raise ValueError(f"--rerun: {bad} are not finished runs of profile {cfg.name!r} in {out} "
                             f"(keys look like {jobs[0].key}; see results.json); nothing was changed")
    out.mkdir(parents=True, exist_ok=True)
    with run_lock(out, "nvsm bench", name="bench.lock"):
        return _run_bench_locked(cfg, jobs, out, progress, max_hours, rerun_stale, tuple(rerun))


def _run_bench_locked(cfg: BenchConfig, jobs: list[Job], out: Path, progress: bool, max_hours: float | None, rerun_stale: bool,
                      rerun: tuple[str, ...] = ()) -> Path:
    if (rerun_stale or rerun) and (out / "results.json").exists():
        res = _load_results(out / "results.json")
        stale = stale_runs(cfg, res) if rerun_stale else {}
        stale.update({k: "asked to re-run (--rerun)" for k in rerun if k not in stale})
        for key, why in stale.items():
            folder = out / "runs" / key
            if folder.exists():
                n = 1
                while folder.with_name(f"{folder.name}.superseded-{n}").exists():
                    n += 1
                folder.rename(folder.with_name(f"{folder.name}.superseded-{n}"))
            res.setdefault("superseded", []).append({"key": key, "why": why, **res["runs"].pop(key)})
            log.warning("re-running %s (%s)", key, why)
        if stale:
            _save_results(out / "results.json", res)
    if not Path(cfg.data, "dataset.json").exists():
        log.info("building the rendered benchmark in %s", cfg.data)
        build_synth(cfg.data, SynthConfig(), progress=progress)
        jobs = validate(cfg)
    res_path = out / "results.json"
    res = _load_results(res_path)
    if (out / "config.json").exists():  # runs from before per-run settings: record the profile they ran with
        legacy = json.loads((out / "config.json").read_text())
        for key, run in res["runs"].items():
            method = key.split("/", 1)[0]
            if run.get("status") == "ok" and "settings" not in run and method in list_methods():
                run["settings"] = _legacy_settings(legacy, method)
    (out / "config.json").write_text(json_text(asdict(cfg), indent=2) + "\n")
    todo = [j for j in jobs if res["runs"].get(j.key, {}).get("status") != "ok"]
    log.info("%d runs, %d finished, %d to do", len(jobs), len(jobs) - len(todo), len(todo))
    t_start = time.perf_counter()

    def out_of_time(n_started: int) -> bool:
        if max_hours is None or n_started == 0 or time.perf_counter() - t_start <= 3600 * max_hours:
            return False
        log.warning("stopping after %.2f hours (max_hours=%s): re-run the same command to continue", (time.perf_counter() - t_start) / 3600, max_hours)
        return True

    bar = tqdm(total=len(todo), desc=f"bench {cfg.name}", disable=not progress)
    if cfg.parallel > 1 and len(todo) > 1:
        # One run per task, in plan order, at most ``parallel`` at once, each in a fresh process (spawned:
        # no OpenMP state inherited through fork); each result is saved as it arrives, so an
        # interrupted call loses only the runs under way.
        threads = max(1, torch.get_num_threads() // cfg.parallel)
        queue, running = list(todo), {}
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=cfg.parallel, mp_context=ctx, max_tasks_per_child=1) as ex:
            while queue or running:
                while queue and len(running) < cfg.parallel:
                    if out_of_time(len(todo) - len(queue)):
                        queue.clear()  # start nothing more; the runs under way finish
                        break
                    j = queue.pop(0)
                    log.info("run %s (%d threads)", j.key, threads)
                    running[ex.submit(_worker, asdict(cfg), j, threads, False)] = (j, time.perf_counter())
                done, _ = wait(running, return_when=FIRST_COMPLETED)
                for f in done:
                    j, t_job = running.pop(f)
                    try:
                        outcome = f.result()
                    except Exception as exc:  # the worker process itself died (e.g. out of memory)

                        outcome = {"status": "failed", "error": f"worker process: {exc!r}", "seconds": round(time.perf_counter() - t_job, 1),
                                   "records": [], "machine": machine(), "nvsm_version": __version__}
                        log.error("run %s: worker process failed: %r", j.key, exc)
                    res["runs"][j.key] = outcome
                    _save_results(res_path, res)
                    bar.update()
    else:
        for n_done, j in enumerate(todo):
            if out_of_time(n_done):
                break
            log.info("run %s", j.key)
            res["runs"][j.key] = _run_safely(cfg, j, False)
            _save_results(res_path, res)
            bar.update()
    bar.close()
    write_tables(res, out, cfg)
    return res_path


def flat_records(res: dict[str, Any]) -> list[dict[str, Any]]:
    """All result records of the finished runs."""
    return [r for run in res["runs"].values() if run["status"] == "ok" for r in run["records"]]




def _mean(xs):
    xs = [x for x in xs if x is not None and not (isinstance(x, float) and math.isnan(x))]
    return sum(xs) / len(xs) if xs else float("nan")


def _pick(recs, m, s=None, c=None, lv=0):
    """The records of method ``m`` (and budget ``s``, category ``c`` when given) at level ``lv``."""
    return [r for r in recs if r["method"] == m and (s is None or r["shots"] == s) and (c is None or r["category"] == c) and r["occlusion_level"] == lv]


def _category_mean(rs, key):
    """Mean over seeds per category, then over categories (``nan`` without records)."""
    return _mean([_mean([r[key] for r in rs if r["category"] == c]) for c in {r["category"] for r in rs}])


def bench_command(cfg: BenchConfig) -> str:
    """The ``nvsm bench`` command line that runs the profile ``cfg`` into its output folder."""
    spec = cfg.name if (PROFILE_DIR / f"{cfg.name}.yaml").exists() else f"PROFILE.yaml (profile {cfg.name})"
    return f"nvsm bench --config {spec}" + (f" --out {cfg.out}" if cfg.out else "")


def write_tables(res: dict[str, Any], out: Path, cfg: BenchConfig) -> Path:
    """``tables.md`` and the plots from ``results.json`` (nothing typed in)."""
    recs = flat_records(res)
    methods = [m for m in list_methods() if any(r["method"] == m for r in recs)]
    shots = sorted({r["shots"] for r in recs})
    cats = sorted({r["category"] for r in recs})
    levels = sorted({r["occlusion_level"] for r in recs})
    seeds = sorted({r["seed"] for r in recs})
    machines = [run["machine"] for run in res["runs"].values() if run.get("status") == "ok" and "machine" in run]
    lines = [f"# nvsm bench: {cfg.name}", "", *provenance_lines(bench_command(cfg), cfg.data, machines),
             f"Categories {', '.join(cats)}, seeds {seeds}; every number is the mean over categories and seeds of "
             "the test accuracy at L0 (no occlusion) unless a column says otherwise. The tables are computed from "
             "`results.json` (`--tables-only` rewrites them without running anything).", ""]
    planned = plan_jobs(cfg)
    done = {k for k, run in res["runs"].items() if run["status"] == "ok"}
    missing = [j.key for j in planned if j.key not in done]
    if missing:
        lines += [f"**Partial: {len(planned) - len(missing)} of {len(planned)} runs of the profile have finished** "
                  f"(next to run: {', '.join(missing[:3])}{', ...' if len(missing) > 3 else ''}). "
                  f"A value marked * is the mean over the finished runs only, not over the profile's {len(cfg.categories)} categories x {len(cfg.seeds)} seeds.", ""]
    want = {(c, sd) for c in cfg.categories for sd in cfg.seeds}

    def star(rs) -> str:
        return "*" if missing and not want <= {(r["category"], r["seed"]) for r in rs} else ""

    lines += ["## Table 1: mean over categories, L0", "", "| method | " + " | ".join(f"{s} labels: Acc@pi/6 | Acc@pi/18 | median (deg)" for s in shots) + " |",
              "|---|" + "---|---|---|" * len(shots)]
    for m in methods:
        cells = []
        for s in shots:
            rs = _pick(recs, m, s)
            cells += [f"{100 * _category_mean(rs, 'acc_pi_6'):.1f}{star(rs)}", f"{100 * _category_mean(rs, 'acc_pi_18'):.1f}{star(rs)}", f"{_category_mean(rs, 'median_error_deg'):.1f}{star(rs)}"] if rs else ["-"] * 3
        lines.append(f"| {get_method(m).title} | " + " | ".join(cells) + " |")
    lines += ["", "## Per category: Acc@pi/6 (%) at L0", "", "| method | labels | " + " | ".join(cats) + " | mean |", "|---|---|" + "---|" * (len(cats) + 1)]
    for m in methods:
        for s in shots:
            vals = [_mean([r["acc_pi_6"] for r in _pick(recs, m, s, c)]) for c in cats]
            rs = _pick(recs, m, s)
            lines.append(f"| {get_method(m).title} | {s} | " + " | ".join(f"{100 * v:.1f}" if not math.isnan(v) else "-" for v in vals) + (f" | {100 * _mean(vals):.1f}{star(rs)} |" if rs else " | - |"))
    lines += _against_nvsm(recs, methods, shots)
    top = levels[-1]
    lines += ["", "## Table 2: Acc@pi/6 (%) per occlusion level, mean over categories", "",
              "| method | labels | " + " | ".join(f"L{lv}" for lv in levels) + (f" | kept at L{top} (% of L0) |" if top else " |"),
              "|---|---|" + "---|" * (len(levels) + bool(top))]
    for m in methods:
        for s in shots:
            per_level = [_pick(recs, m, s, None, lv) for lv in levels]
            accs = [100 * _category_mean(rs, "acc_pi_6") for rs in per_level]
            cells = [f"{a:.1f}{star(rs)}" if rs else "-" for a, rs in zip(accs, per_level)]
            if top:
                cells.append(f"{100 * accs[-1] / accs[0]:.0f}{star(_pick(recs, m, s))}" if accs[0] > 0 and not math.isnan(accs[-1]) else "-")
            lines.append(f"| {get_method(m).title} | {s} | " + " | ".join(cells) + " |")
    order = {j.key: i for i, j in enumerate(plan_jobs(cfg))}
    pl = sorted(((k, run) for k, run in res["runs"].items() if run["status"] == "ok" and run["records"] and run["records"][0].get("pseudo")),
                key=lambda kv: order.get(kv[0], len(order)))  # in the order the runs are planned, re-runs included
    if pl:
        lines += ["", "## Pseudo-labels (training pool; accuracy against the ground truth the training never sees)", "", "| run | pseudo-labelled | within pi/6 (%) | median error (deg) |", "|---|---|---|---|"]
        for k, run in pl:
            seen = set()
            for r in run["records"]:
                p = r["pseudo"]
                if r["category"] in seen or not p:
                    continue
                seen.add(r["category"])
                acc = f"{100 * p['pseudo_acc_pi_6']:.1f}" if p.get("pseudo_acc_pi_6") is not None else "-"
                med = f"{p['pseudo_median_error_deg']:.1f}" if p.get("pseudo_median_error_deg") is not None else "-"
                lines.append(f"| {k}{'' if k.split('/')[1] != 'all' else ' ' + r['category']} | {p.get('n_pseudo')} / {p.get('pool')} | {acc} | {med} |")
    failed = [k for k, run in res["runs"].items() if run["status"] != "ok"]
    if failed:
        lines += ["", f"Failed runs ({len(failed)}): " + ", ".join(failed) + " (see their error.txt)."]
    secs = sum(run.get("seconds") or 0.0 for run in res["runs"].values())
    mach = next((run["machine"] for run in res["runs"].values() if "machine" in run), {})
    shared = any(run.get("machine", {}).get("torch_threads", 0) < (run.get("machine", {}).get("cpus") or 0) for run in res["runs"].values())
    side = " (some ran side by side, `parallel`, each on a share of the threads: their times overlap)" if shared else ""
    lines += ["", f"Run time summed over the runs: {secs / 60:.1f} minutes{side}, on {mach.get('cpus')} CPUs ({mach.get('processor')}, GPU: {mach.get('cuda')}); "
              f"results in `results.json`, plots `accuracy_vs_labels.png`, `accuracy_vs_occlusion.png`.", ""]
    (out / "tables.md").write_text("\n".join(lines))
    _plots(recs, methods, shots, levels, out)
    return out / "tables.md"


def nvsm_lead(recs: list[dict[str, Any]], other: str, shots: int, level: int = 0) -> tuple[float, float, int] | None:
    """NVSM's Acc@pi/6 minus ``other``'s, over the (category, seed) pairs both have finished.

    Returns ``(difference, standard_error, pairs)`` as fractions, or ``None`` when they share no pair.
    The difference is the mean over the shared pairs of the two accuracies' difference, so a partial
    block compares like with like. The standard error is the test set's binomial sampling error alone,
    unpaired, ``sqrt(sum_i p_i (1 - p_i) / n_i + q_i (1 - q_i) / m_i) / pairs``; both methods are scored on
    the same images, so it overstates the noise of the difference, and seed-to-seed training variation
    is not in it.
    """
    def by_pair(m):
        return {(r["category"], r["seed"]): r for r in _pick(recs, m, shots, None, level)}

    a, b = by_pair("nvsm"), by_pair(other)
    pairs = sorted(set(a) & set(b))
    if not pairs:
        return None
    diff = sum(a[k]["acc_pi_6"] - b[k]["acc_pi_6"] for k in pairs) / len(pairs)
    var = sum(r["acc_pi_6"] * (1 - r["acc_pi_6"]) / r["n"] for k in pairs for r in (a[k], b[k]))
    return diff, math.sqrt(var) / len(pairs), len(pairs)


def _against_nvsm(recs, methods, shots) -> list[str]:
    """Markdown: NVSM minus each baseline per budget, with its standard error (see :func:`nvsm_lead`)."""
    others = [m for m in methods if m != "nvsm"]
    if "nvsm" not in methods or not others:
        return []
    lines = ["", "## NVSM minus each baseline: Acc@pi/6 (points) at L0", "",
             "Over the (category, seed) pairs both have finished (how many in brackets). +- is one standard error from the size of the "
             "test set alone (binomial, unpaired: an overestimate for two methods scored on the same images; seed-to-seed variation "
             "is not in it). A lead under two standard errors is within the noise.", "",
             "| baseline | " + " | ".join(f"{s} labels" for s in shots) + " |", "|---|" + "---|" * len(shots)]
    for m in others:
        cells = []
        for s in shots:
            got = nvsm_lead(recs, m, s)
            cells.append("-" if got is None else f"{100 * got[0]:+.1f} +- {100 * got[1]:.1f} ({got[2]})")
        lines.append(f"| {get_method(m).title} | " + " | ".join(cells) + " |")
    return lines


def _plots(recs, methods, shots, levels, out: Path) -> None:
    import matplotlib  # imported on use: about a second of start-up that only plots need

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt



    def mean(m, s, lv):
        return 100 * _category_mean(_pick(recs, m, s, None, lv), "acc_pi_6")

    fig, ax = plt.subplots(figsize=(5, 3.5))
    for m in methods:
        ax.plot(shots, [mean(m, s, 0) for s in shots], "o-", color=get_method(m).colour, label=get_method(m).title)
    ax.set_xlabel("labelled images")
    ax.set_ylabel("Acc@pi/6 at L0 (%)")
    ax.set_xticks(shots)
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    save_figure(fig, out / "accuracy_vs_labels.png")
    fig, axes = plt.subplots(1, len(shots), figsize=(4 * len(shots), 3.4), sharey=True, squeeze=False)
    for ax, s in zip(axes[0], shots):
        for m in methods:
            ax.plot(levels, [mean(m, s, lv) for lv in levels], "o-", color=get_method(m).colour, label=get_method(m).title)
        ax.set_title(f"{s} labels", fontsize=9)
        ax.set_xlabel("occlusion level")
        ax.set_xticks(levels, [f"L{lv}" for lv in levels])
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("Acc@pi/6 (%)")
    axes[0][0].legend(fontsize=8)
    save_figure(fig, out / "accuracy_vs_occlusion.png")
