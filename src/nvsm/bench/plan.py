"""Which runs a profile makes (:func:`plan_jobs`), their configurations (:func:`method_configs`), the
check of a profile before anything trains (:func:`validate`) and of finished runs made with other
settings (:func:`stale_runs`)."""

from __future__ import annotations

import dataclasses
import json
import logging
from dataclasses import asdict
from pathlib import Path
from typing import Any

from nvsm import backbones
from nvsm.bench.config import RESULTS_FORMAT, BenchConfig, Job
from nvsm.bench.launch import check_launch
from nvsm.data.format import Dataset
from nvsm.experiments import Run
from nvsm.io import json_text
from nvsm.methods import Task, get_method, list_methods

log = logging.getLogger(__name__)


def settings_by_method() -> dict[str, tuple[str, ...]]:
    """The profile settings each registered method's results depend on (:attr:`nvsm.methods.Method.sections`).
    Every finished run records its own; a profile resumed into a results folder must keep them for the
    runs it keeps (methods, categories, budgets and seeds may grow; ``parallel``, ``device``, ``devices``,
    ``executor`` and ``slurm`` may change)."""
    return {m: get_method(m).sections for m in list_methods()}


def run_settings(cfg: BenchConfig, method: str) -> dict[str, Any]:
    """The settings a ``method`` run depends on (:meth:`nvsm.methods.Method.settings`), as JSON values."""
    return get_method(method).settings(cfg)


def legacy_settings(profile: dict[str, Any], method: str) -> dict[str, Any]:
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


def library_default(part: str, key: str) -> Any:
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
        then = run.get("settings") or (legacy_settings(legacy, method) if legacy else None)
        if then is None:
            continue
        now = run_settings(cfg, method)
        diff = [f"{k}: {then.get(k)!r} then, {now[k]!r} now" for k in now if then.get(k) != now[k]]
        if not diff and run.get("resolved"):  # the same profile, but library defaults may have changed
            res_now = resolved_settings(cfg, Job.from_key(key))
            then_r = run["resolved"]
            # a setting added to the library since the run, now at its default, is no change: a new
            # setting's default keeps the behaviour from before it existed
            diff = [
                f"{name}.{k}: {then_r.get(name, {}).get(k)!r} then, {v!r} now"
                for name, d in res_now.items()
                for k, v in d.items()
                if then_r.get(name, {}).get(k) != v
                and not (k not in then_r.get(name, {}) and v == library_default(name, k))
            ]
        if diff:
            out[key] = "; ".join(diff)
    return out


def validate(cfg: BenchConfig, rerun_stale: bool = False) -> list[Job]:
    """Check everything before training; return the jobs.

    Raises:
        ValueError: unknown method, category or budget; a budget the pool cannot hold; ``parallel``
            not a positive integer; bad ``executor``, ``devices`` or ``slurm`` settings
            (:func:`nvsm.bench.launch.check_launch`); the backbone's ImageNet weights do not load (e.g. ``resnet50``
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
    check_launch(cfg)  # executor, devices, slurm settings
    # each section's settings were checked against its class when the profile was built (BenchConfig.__post_init__)
    one_per_method = [
        Job(m, "all" if get_method(m).pools_categories else cfg.categories[0], cfg.shots[0], cfg.seeds[0])
        for m in cfg.methods
    ]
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
        raise ValueError(
            f"data: {cfg.data} holds no dataset (no dataset.json): convert PASCAL3D+ or KITTI into it with `nvsm "
            "data pascal3d "
            f"--root ... --out {cfg.data}` or `nvsm data kitti --root ... --out {cfg.data}`, or build the rendered "
            "benchmark with "
            f"`nvsm data synth --out {cfg.data}` (or `build_data: true` in the profile)"
        )
    res = cfg.out_dir / "results.json"
    if res.exists():
        try:
            old = json.loads(res.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"{res}: unreadable results file ({exc}); move it away") from exc
        if not isinstance(old, dict) or old.get("format") != RESULTS_FORMAT:
            raise ValueError(
                f"{res}: a results file from another nvsm version (format "
                f"{old.get('format') if isinstance(old, dict) else '?'}, "
                f"expected {RESULTS_FORMAT}); move it away or choose another out folder; nothing was overwritten"
            )
        stale = stale_runs(cfg, old)
        if stale and not rerun_stale:
            first = next(iter(stale.values()))
            raise ValueError(
                f"{res}: {len(stale)} finished run(s) "
                f"({', '.join(sorted(stale)[:3])}{', ...' if len(stale) > 3 else ''}) were made with other settings "
                f"({first}); continuing would mix them in one table. Re-run them with --rerun-stale (the old "
                "results and run folders are kept "
                "as superseded), or choose another out folder; nothing was overwritten"
            )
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


def job_run(cfg: BenchConfig, job: Job) -> Run:
    """The job as a run of the experiment (:class:`nvsm.experiments.Run`): its folder
    ``runs/<key>``, its method, what it learns from (every category of the profile for a method
    that pools them) and its configuration objects (:func:`method_configs`)."""
    cats = tuple(cfg.categories) if get_method(job.method).pools_categories else (job.category,)
    task = Task(cfg.data, cats, job.shots, job.seed, cfg.tau)
    return Run(f"runs/{job.key}", job.method, task, method_configs(cfg, job))


def resolved_settings(cfg: BenchConfig, job: Job) -> dict[str, Any]:
    """:func:`method_configs` as JSON values, without :data:`VOLATILE` fields: what a run records,
    so that a change of a library default is seen on resuming as well as a change of the profile."""
    out = {}
    for name, obj in method_configs(cfg, job).items():
        if dataclasses.is_dataclass(obj):  # plain values (NeMo's final_passes) are profile settings, recorded as such
            out[name] = {k: v for k, v in json.loads(json_text(asdict(obj))).items() if k not in VOLATILE}
    return out
