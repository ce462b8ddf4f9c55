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

A profile is an experiment of the registry :mod:`nvsm.experiments` (``bench/<profile>``): each job
resolves into a run of the method registry (:func:`job_run`) trained with
:meth:`nvsm.methods.Method.fit` and evaluated through :meth:`nvsm.methods.Method.load`; ``<out>/config.yaml``,
written before anything trains, holds the profile and every run's resolved configuration.

Runs go one after another, side by side in processes (``parallel``), one per GPU (``devices``), or
as SLURM jobs through submitit (``executor``; :mod:`nvsm.bench.launch`). Finished runs are skipped
on a re-run; a failing run is recorded with ``status: failed`` and the rest go on. The configuration
is checked completely (methods, categories, budgets against the pools, an existing results file's
version) before anything trains, and nothing computed is overwritten.
"""

from nvsm.bench.config import PROFILE_DIR, RESULTS_FORMAT, BenchConfig, Job
from nvsm.bench.launch import EXECUTORS, SLURM_SETTINGS, check_launch, parse_devices, slots
from nvsm.bench.plan import (
    VOLATILE,
    config_classes,
    job_run,
    legacy_settings,
    library_default,
    method_configs,
    plan_jobs,
    resolved_settings,
    run_settings,
    settings_by_method,
    stale_runs,
    validate,
)
from nvsm.bench.runner import RunClock, run_bench, run_job, run_safely
from nvsm.bench.tables import bench_command, flat_records, nvsm_lead, write_tables

__all__ = [
    "BenchConfig",
    "EXECUTORS",
    "SLURM_SETTINGS",
    "Job",
    "PROFILE_DIR",
    "RESULTS_FORMAT",
    "RunClock",
    "VOLATILE",
    "bench_command",
    "check_launch",
    "config_classes",
    "flat_records",
    "job_run",
    "legacy_settings",
    "library_default",
    "method_configs",
    "nvsm_lead",
    "parse_devices",
    "plan_jobs",
    "resolved_settings",
    "run_bench",
    "run_job",
    "run_safely",
    "run_settings",
    "settings_by_method",
    "slots",
    "stale_runs",
    "validate",
    "write_tables",
]
