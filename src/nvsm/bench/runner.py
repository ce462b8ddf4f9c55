"""Running a profile's runs: one at a time or in a process pool, one call per output folder (a lock),
results recorded as they finish (:func:`run_bench`), the time of interrupted calls counted (:class:`RunClock`)."""

from __future__ import annotations

import json
import logging
import os
import platform
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch
from tqdm import tqdm

from nvsm.bench.config import RESULTS_FORMAT, BenchConfig, Job
from nvsm.bench.launch import make_launcher, runs_in_workers, slots, threads_per_run
from nvsm.bench.plan import (
    job_run,
    legacy_settings,
    resolved_settings,
    run_settings,
    stale_runs,
    validate,
)
from nvsm.bench.tables import write_tables
from nvsm.data.format import Dataset
from nvsm.data.synth import SynthConfig, build_synth
from nvsm.experiments import write_experiment_config
from nvsm.io import json_text, machine, run_lock
from nvsm.methods import list_methods
from nvsm.version import __version__

log = logging.getLogger(__name__)


def run_job(cfg: BenchConfig, job: Job, progress: bool = False, seconds_before: float = 0.0) -> list[dict[str, Any]]:
    """Train and evaluate one job; returns its result records (one per category and level).

    ``seconds_before``: time earlier, interrupted calls spent on this run (see :class:`RunClock`),
    counted in the records' ``train_seconds`` (an interrupted call never reached the evaluation)."""
    spec = job_run(cfg, job)
    run = cfg.out_dir / spec.folder
    run.mkdir(parents=True, exist_ok=True)
    ds = Dataset(cfg.data)
    t0 = time.perf_counter()
    stats = spec.fit(run, progress=progress)
    train_s = seconds_before + time.perf_counter() - t0
    predictor = spec.load(run)
    recs: list[dict[str, Any]] = []
    base = dict(method=job.method, shots=job.shots, seed=job.seed)
    for c in spec.task.categories:
        ev = predictor.evaluate(ds.split(c, "test"), device=cfg.device, progress=progress)
        for lv, m in ev.levels.items():
            recs.append(
                {
                    **base,
                    "category": c,
                    "occlusion_level": lv,
                    **m,
                    "train_seconds": train_s,
                    "inference_seconds_per_image": ev.seconds_per_image,
                    "pseudo": stats.get(c),
                }
            )
    return recs


def _load_results(path: Path) -> dict[str, Any]:
    if path.exists():
        return json.loads(path.read_text())
    return {"format": RESULTS_FORMAT, "nvsm_version": __version__, "runs": {}}


def _save_results(path: Path, res: dict[str, Any]) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json_text(res, indent=1) + "\n")
    tmp.replace(path)


def _worker(
    cfg_dict: dict[str, Any], job: Job, threads: int | None, gpu: str | None = None, device: int | None = None
) -> dict[str, Any]:
    """Run one job in a worker process or cluster job; returns its outcome (:func:`run_safely`).

    ``threads``: torch threads (``None``: torch's default). ``gpu``: this process's
    ``CUDA_VISIBLE_DEVICES``, set before CUDA starts, so the run's ``cuda`` is that GPU alone;
    ``device`` the profile's number for it. The outcome's ``placement`` records what the process saw
    (``CUDA_VISIBLE_DEVICES``, host, process id, the GPU's name and UUID when the run used CUDA).

    Raises:
        RuntimeError: CUDA was started in this process before the GPU could be pinned.
    """
    if gpu is not None:
        if torch.cuda.is_initialized():
            raise RuntimeError(f"worker for {job.key}: CUDA started before CUDA_VISIBLE_DEVICES={gpu} was set")
        os.environ["CUDA_VISIBLE_DEVICES"] = gpu
    if threads:
        torch.set_num_threads(max(1, int(threads)))
    outcome = run_safely(BenchConfig(**cfg_dict), job, False)
    placement: dict[str, Any] = {
        "cuda_visible_devices": os.environ.get("CUDA_VISIBLE_DEVICES"),
        "device": device,
        "host": platform.node(),
        "pid": os.getpid(),
    }
    if torch.cuda.is_initialized():
        props = torch.cuda.get_device_properties(0)
        placement.update(gpu_name=props.name, gpu_uuid=str(getattr(props, "uuid", "")) or None)
    outcome["placement"] = placement
    return outcome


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

    def __enter__(self) -> RunClock:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._t0 = time.perf_counter()
        self._thread.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self._stop.set()
        self._thread.join()
        self.write()


def run_safely(cfg: BenchConfig, job: Job, progress: bool) -> dict[str, Any]:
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
    return {
        "status": status,
        "error": err,
        "seconds": round(seconds, 1),
        "records": recs,
        "machine": machine(),
        "nvsm_version": __version__,
        "settings": run_settings(cfg, job.method),
        "resolved": resolved_settings(cfg, job),
    }


def run_bench(
    cfg: BenchConfig,
    progress: bool = True,
    max_hours: float | None = None,
    rerun_stale: bool = False,
    rerun: tuple[str, ...] = (),
) -> Path:
    """Run (or resume) a profile; returns ``<out>/results.json``.

    With ``max_hours``, no run starts after that many hours (the one under way finishes; every call
    runs at least one): a long profile can be run in pieces, each call continuing where the last stopped. Tables and
    plots are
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
            raise ValueError(
                f"--rerun: {bad} are not finished runs of profile {cfg.name!r} in {out} "
                f"(keys look like {jobs[0].key}; see results.json); nothing was changed"
            )
    out.mkdir(parents=True, exist_ok=True)
    with run_lock(out, "nvsm bench", name="bench.lock"):
        return _run_bench_locked(cfg, jobs, out, progress, max_hours, rerun_stale, tuple(rerun))


def _run_bench_locked(
    cfg: BenchConfig,
    jobs: list[Job],
    out: Path,
    progress: bool,
    max_hours: float | None,
    rerun_stale: bool,
    rerun: tuple[str, ...] = (),
) -> Path:
    # the profile and every run's resolved configuration, before anything trains
    write_experiment_config(out, cfg, {j.key: job_run(cfg, j).to_dict() for j in jobs})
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
                run["settings"] = legacy_settings(legacy, method)
    (out / "config.json").write_text(json_text(asdict(cfg), indent=2) + "\n")
    todo = [j for j in jobs if res["runs"].get(j.key, {}).get("status") != "ok"]
    log.info("%d runs, %d finished, %d to do", len(jobs), len(jobs) - len(todo), len(todo))
    t_start = time.perf_counter()

    def out_of_time(n_started: int) -> bool:
        if max_hours is None or n_started == 0 or time.perf_counter() - t_start <= 3600 * max_hours:
            return False
        log.warning(
            "stopping after %.2f hours (max_hours=%s): re-run the same command to continue",
            (time.perf_counter() - t_start) / 3600,
            max_hours,
        )
        return True

    bar = tqdm(total=len(todo), desc=f"bench {cfg.name}", disable=not progress)
    if runs_in_workers(cfg, len(todo)):
        _run_in_workers(cfg, todo, res, res_path, out_of_time, bar)
    else:
        for n_done, j in enumerate(todo):
            if out_of_time(n_done):
                break
            log.info("run %s", j.key)
            outcome = run_safely(cfg, j, False)
            outcome["placement"] = {"executor": "in-process", "host": platform.node(), "pid": os.getpid(), "slots": 1}
            res["runs"][j.key] = outcome
            _save_results(res_path, res)
            bar.update()
    bar.close()
    write_tables(res, out, cfg)
    return res_path


def _run_in_workers(
    cfg: BenchConfig,
    todo: list[Job],
    res: dict[str, Any],
    res_path: Path,
    out_of_time: Callable[[int], bool],
    bar: tqdm,
) -> None:
    """Run ``todo`` in worker processes or jobs (:mod:`nvsm.bench.launch`), in plan order, at most one
    per slot at a time; each outcome is saved into ``res`` as it arrives, so an interrupted call loses
    only the runs under way. A worker or job that dies is recorded as a failed run; if this call is
    stopped (Ctrl-C), the jobs it submitted are cancelled (they resume from their checkpoints in the
    next call)."""
    free = slots(cfg, len(todo))
    n_slots = len(free)  # runs that may go on at once (per GPU: one GPU each)
    threads = threads_per_run(cfg, len(free))
    launcher = make_launcher(cfg, len(free))
    queue, running = list(todo), {}
    try:
        while queue or running:
            while queue and free:
                if out_of_time(len(todo) - len(queue)):
                    queue.clear()  # start nothing more; the runs under way finish
                    break
                j, slot = queue.pop(0), free.pop(0)
                h = launcher.submit(_worker, asdict(cfg), j, threads, slot.gpu, slot.device, name=j.key)
                where = launcher.describe(h)
                log.info(
                    "run %s: %s%s%s, %s threads",
                    j.key,
                    where["executor"],
                    f" job {where['job_id']}" if "job_id" in where else "",
                    f", GPU {slot.device}" if slot.device is not None else "",
                    threads or "default",
                )
                running[h] = (j, slot, time.perf_counter())
            for h in launcher.wait(running):
                j, slot, t_job = running.pop(h)
                free.append(slot)
                try:
                    outcome = launcher.result(h)
                except Exception as exc:  # the worker process or job itself died (out of memory, time, node)
                    outcome = {
                        "status": "failed",
                        "error": f"worker process: {exc!r}" if launcher.name == "pool" else str(exc),
                        "seconds": round(time.perf_counter() - t_job, 1),
                        "records": [],
                        "machine": machine(),
                        "nvsm_version": __version__,
                    }
                    log.error("run %s: worker failed: %s", j.key, exc)
                outcome["placement"] = {**outcome.get("placement", {}), **launcher.describe(h), "slots": n_slots}
                res["runs"][j.key] = outcome
                _save_results(res_path, res)
                bar.update()
    except BaseException:
        launcher.cancel(running)
        raise
    finally:
        launcher.close()
