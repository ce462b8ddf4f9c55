"""Where a profile's runs run: on this machine's CPU threads or GPUs, or as cluster jobs.

The bench schedules runs itself only as far as "at most this many at once, in plan order"; the
processes or jobs come from an existing engine:

* ``pool`` (the default): worker processes on this machine (:class:`PoolLauncher`, a spawned
  :class:`concurrent.futures.ProcessPoolExecutor`, one fresh process per run);
* ``submitit``: one SLURM job per run through `submitit <https://github.com/facebookincubator/submitit>`_
  (:class:`SubmititLauncher`), with the profile's ``slurm`` settings (partition, time, GPUs, ...);
* ``local``: the same jobs through submitit's ``LocalExecutor`` (subprocesses of this machine, the
  code path of the cluster but without SLURM; what the tests use).

submitit rather than Ray: it is a small pure-Python package that only writes an ``sbatch`` script
and reads the pickled result back; it needs no daemon or cluster of its own, SLURM stays the
scheduler and accounts for the jobs, and a job's logs are plain files. Ray needs a running Ray
cluster (a head node and workers started on the SLURM allocation) before anything can be
submitted. submitit is imported only when one of its executors is asked for (``pip install
nvsm[cluster]``).

Devices: with several GPUs (``devices``, default every visible one when the profile's ``device``
is ``cuda``) each run gets one :class:`Slot`, a GPU of its own, and its worker process sees only
that GPU (``CUDA_VISIBLE_DEVICES`` set before CUDA starts), so the run's ``cuda`` is that device.
On SLURM the scheduler places the jobs and sets ``CUDA_VISIBLE_DEVICES`` itself.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import shutil
import time
from collections.abc import Callable, Iterable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from nvsm.bench.config import BenchConfig
from nvsm.configs.launch import EXECUTORS

log = logging.getLogger(__name__)

SLURM_SETTINGS: dict[str, tuple[type, ...]] = {
    "partition": (str,),
    "time": (int,),
    "gpus_per_node": (int,),
    "cpus_per_task": (int,),
    "mem_gb": (int, float),
    "account": (str,),
    "qos": (str,),
    "constraint": (str,),
    "setup": (list, tuple),
    "max_jobs": (int,),
}
"""The keys of a profile's ``slurm`` section and their types: ``partition``, ``time`` (minutes a job
may run), ``gpus_per_node`` (default 1 when ``device`` is ``cuda``, else 0), ``cpus_per_task``
(also the job's torch threads), ``mem_gb``, ``account``, ``qos``, ``constraint``, ``setup`` (shell
lines run before the job, e.g. activating the environment) and ``max_jobs`` (jobs queued at once;
default every run of the profile). The ``local`` executor uses ``time`` and ``setup`` too."""

POLL_SECONDS = {"submitit": 30.0, "local": 0.5}
"""How often the state of submitted jobs is looked at (SLURM's accounting is slow to ask)."""


def parse_devices(text: str) -> tuple[int, ...]:
    """``"0,1,3"`` (``--devices``) as ``(0, 1, 3)``.

    Raises:
        ValueError: not a comma-separated list of whole numbers, naming ``--devices``.
    """
    try:
        out = tuple(int(x) for x in text.split(",") if x.strip() != "")
    except ValueError:
        raise ValueError(f"--devices: expected GPU numbers separated by commas (e.g. 0,1), got {text!r}") from None
    if not out:
        raise ValueError(f"--devices: expected GPU numbers separated by commas (e.g. 0,1), got {text!r}")
    return out


def visible_gpus() -> list[str]:
    """The GPUs this process may use, as they must be named in a worker's ``CUDA_VISIBLE_DEVICES``:
    the entries of this process's own ``CUDA_VISIBLE_DEVICES`` when it is set (so device ``k`` of a
    profile is the ``k``-th of them, as ``cuda:k`` would be), else ``0 .. n-1`` over the GPUs torch
    sees (none without CUDA)."""
    env = os.environ.get("CUDA_VISIBLE_DEVICES")
    if env is not None:
        return [x.strip() for x in env.split(",") if x.strip()]
    return [str(k) for k in range(torch.cuda.device_count())] if torch.cuda.is_available() else []


def check_launch(cfg: BenchConfig) -> None:
    """Check a profile's ``executor``, ``devices`` and ``slurm`` settings (before anything trains).

    Raises:
        ValueError: an unknown executor; devices that are not distinct whole numbers >= 0, that
            this machine does not have (with a ``cuda`` device), that go with a ``device`` naming
            one GPU (``cuda:1``) or with the ``submitit`` executor (SLURM places its jobs); an
            unknown ``slurm`` setting or one of the wrong type; or a missing ``sbatch`` for
            ``submitit``. Each message names the setting.
    """
    if cfg.executor not in EXECUTORS:
        raise ValueError(f"executor: unknown {cfg.executor!r} (known: {', '.join(EXECUTORS)})")
    if not isinstance(cfg.slurm, dict):
        raise ValueError(f"slurm: expected a mapping of SLURM job settings, got {cfg.slurm!r}")
    unknown = sorted(set(cfg.slurm) - set(SLURM_SETTINGS))
    if unknown:
        raise ValueError(f"slurm: unknown settings {unknown} (known: {sorted(SLURM_SETTINGS)})")
    for k, v in cfg.slurm.items():
        types = SLURM_SETTINGS[k]
        if isinstance(v, bool) or not isinstance(v, types):
            raise ValueError(f"slurm.{k}: expected {' or '.join(t.__name__ for t in types)}, got {v!r}")
        if isinstance(v, (int, float)) and v < (0 if k == "gpus_per_node" else 1):
            raise ValueError(f"slurm.{k}: must be {'>= 0' if k == 'gpus_per_node' else 'positive'}, got {v!r}")
    if cfg.devices is not None:
        devs = tuple(cfg.devices)
        if not devs or any(isinstance(d, bool) or not isinstance(d, int) or d < 0 for d in devs):
            raise ValueError(f"devices: expected GPU numbers >= 0 (e.g. [0, 1]), got {cfg.devices!r}")
        if len(set(devs)) != len(devs):
            raise ValueError(f"devices: {list(devs)} names a GPU twice (one run per GPU: use parallel for more)")
        if cfg.executor == "submitit":
            raise ValueError(
                f"devices: {list(devs)} with executor submitit: SLURM gives each job its GPUs "
                "(slurm.gpus_per_node); devices are for this machine's GPUs (executor pool or local)"
            )
        if cfg.device.startswith("cuda:"):
            raise ValueError(
                f"devices: {list(devs)} with device {cfg.device!r}: each run is pinned to one of the devices, "
                "so device must be plain 'cuda'"
            )
        if cfg.device == "cuda":
            have = visible_gpus()
            missing = [d for d in devs if d >= len(have)]
            if missing:
                raise ValueError(f"devices: {missing} asked for, but this machine has {len(have)} visible GPU(s)")
        else:
            log.warning(
                "devices %s with device %r: each worker gets its own CUDA_VISIBLE_DEVICES, but the runs use the CPU",
                list(devs),
                cfg.device,
            )
    if cfg.executor == "submitit" and shutil.which("sbatch") is None:
        raise ValueError(
            "executor: submitit submits SLURM jobs, but there is no `sbatch` here; run nvsm bench on a SLURM "
            "login node, or use executor local (submitit's LocalExecutor, this machine) or pool"
        )


def load_submitit() -> Any:
    """The ``submitit`` module.

    Raises:
        ValueError: it is not installed (naming the executor and the extra that installs it).
    """
    try:
        import submitit  # optional: only the submitit and local executors need it
    except ImportError:
        raise ValueError(
            "executor: submitit and local need the submitit package: pip install 'nvsm[cluster]' "
            "(or pip install submitit), or use executor pool"
        ) from None
    return submitit


@dataclass(frozen=True)
class Slot:
    """One place a run can run at a time: ``gpu`` is the value its worker's ``CUDA_VISIBLE_DEVICES``
    is set to (``None``: left as the engine sets it), ``device`` the profile's device number it
    stands for."""

    index: int
    gpu: str | None = None
    device: int | None = None


def resolved_devices(cfg: BenchConfig) -> tuple[tuple[int, ...], bool]:
    """The devices a profile's runs are spread over, and whether the profile named them.

    ``devices`` when given; else, for a ``cuda`` profile run on this machine (executor ``pool`` or
    ``local``), every visible GPU; else none (the runs share the CPU as before)."""
    if cfg.devices is not None:
        return tuple(cfg.devices), True
    if cfg.device == "cuda" and cfg.executor != "submitit":
        return tuple(range(len(visible_gpus()))), False
    return (), False


def slots(cfg: BenchConfig, n_runs: int) -> list[Slot]:
    """The places the runs of one call run in, at most one run in each at a time.

    With devices (:func:`resolved_devices`): ``parallel`` slots per device, device by device
    round-robin, each pinned to its GPU. On the CPU: ``parallel`` slots. For ``submitit``:
    ``slurm.max_jobs`` slots (default ``n_runs``: every run queued at once; SLURM schedules them)."""
    if cfg.executor == "submitit":
        return [Slot(i) for i in range(max(1, int(cfg.slurm.get("max_jobs", n_runs))))]
    devs, _ = resolved_devices(cfg)
    if not devs:
        return [Slot(i) for i in range(cfg.parallel)]
    gpus = visible_gpus() if cfg.device == "cuda" else [str(d) for d in range(max(devs) + 1)]
    per = [(d, gpus[d] if d < len(gpus) else str(d)) for d in devs]
    return [Slot(i, gpu, d) for i, (d, gpu) in enumerate(p for _ in range(cfg.parallel) for p in per)]


def runs_in_workers(cfg: BenchConfig, n_runs: int) -> bool:
    """Whether the runs go to worker processes or jobs (else one after another in this process, as a
    CPU profile with ``parallel: 1`` always did): another executor than ``pool``, devices named, or
    more than one slot for more than one run."""
    if cfg.executor != "pool" or resolved_devices(cfg)[1]:
        return True
    return n_runs > 1 and len(slots(cfg, n_runs)) > 1


def threads_per_run(cfg: BenchConfig, n_slots: int) -> int | None:
    """torch threads for each worker: this machine's threads shared out between the slots (``pool``
    and ``local``), or ``slurm.cpus_per_task`` for a SLURM job (``None``: torch's default there)."""
    if cfg.executor == "submitit":
        return cfg.slurm.get("cpus_per_task")
    return max(1, torch.get_num_threads() // max(1, n_slots))


class PoolLauncher:
    """Worker processes on this machine: a spawned process pool, a fresh process for every run (no
    OpenMP or CUDA state inherited)."""

    name = "pool"

    def __init__(self, workers: int):
        ctx = multiprocessing.get_context("spawn")
        self._ex = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, max_tasks_per_child=1)

    def submit(self, fn: Callable[..., Any], *args: Any, name: str = "run") -> Future:
        """Start ``fn(*args)`` in a fresh worker process (``name`` is for the cluster launcher's job names)."""
        return self._ex.submit(fn, *args)

    def wait(self, handles: Iterable[Future]) -> set[Future]:
        """Block until at least one of ``handles`` has finished; return the finished ones."""
        done, _ = wait(list(handles), return_when=FIRST_COMPLETED)
        return done

    def result(self, handle: Future) -> Any:
        """The worker's return value; raises what killed the worker process."""
        return handle.result()

    def describe(self, handle: Future) -> dict[str, Any]:
        return {"executor": self.name}

    def cancel(self, handles: Iterable[Future]) -> None:
        for h in handles:
            h.cancel()
        self._ex.shutdown(wait=False, cancel_futures=True)

    def close(self) -> None:
        self._ex.shutdown(wait=True)


class SubmititLauncher:
    """One job per run through submitit: SLURM (``kind="submitit"``) or its ``LocalExecutor``
    (``kind="local"``). Job files (the pickled call and result, stdout and stderr) go to ``folder``
    (``<out>/jobs/<job id>_...``).

    Raises:
        ValueError: submitit is not installed (:func:`load_submitit`), or a SLURM setting it refuses.
    """

    def __init__(self, kind: str, folder: Path, slurm: dict[str, Any], gpus_per_node: int, poll_seconds: float):
        submitit = load_submitit()
        self.name, self.poll_seconds = kind, poll_seconds
        self._errors = (submitit.core.utils.UncompletedJobError,)
        minutes = int(slurm.get("time", 7 * 24 * 60))
        if kind == "local":
            self._ex = submitit.LocalExecutor(folder=str(folder))
            # this machine's GPUs are handed out by the bench's slots, not by the executor
            local = {"timeout_min": minutes, "gpus_per_node": 0}
            if "setup" in slurm:
                local["setup"] = [str(x) for x in slurm["setup"]]
            self._ex.update_parameters(**local)
        else:
            self._ex = submitit.SlurmExecutor(folder=str(folder))
            params = {"time": minutes, "gpus_per_node": int(slurm.get("gpus_per_node", gpus_per_node))}
            for k in ("partition", "cpus_per_task", "account", "qos", "constraint"):
                if k in slurm:
                    params[k] = slurm[k]
            if "mem_gb" in slurm:  # sbatch reads a bare number as megabytes
                gb = float(slurm["mem_gb"])
                params["mem"] = f"{int(gb)}GB" if gb == int(gb) else f"{int(gb * 1024)}MB"
            if "setup" in slurm:
                params["setup"] = [str(x) for x in slurm["setup"]]
            try:
                self._ex.update_parameters(**params)
            except ValueError as exc:
                raise ValueError(f"slurm: {exc}") from exc

    def submit(self, fn: Callable[..., Any], *args: Any, name: str = "run") -> Any:
        """Submit ``fn(*args)`` as one job; on SLURM its job name is ``nvsm-<name>`` (``/`` as ``-``), so
        ``squeue`` shows which run it is."""
        if self.name == "submitit":
            self._ex.update_parameters(job_name="nvsm-" + name.replace("/", "-"))
        return self._ex.submit(fn, *args)

    def wait(self, handles: Iterable[Any]) -> list[Any]:
        """Poll until at least one of ``handles`` has finished; return the finished ones."""
        handles = list(handles)
        while True:
            done = [h for h in handles if h.done()]
            if done:
                return done
            time.sleep(self.poll_seconds)

    def result(self, handle: Any) -> Any:
        """The job's return value; a job that died (killed, out of time or memory, lost node) raises
        :class:`RuntimeError` with the job id, its state and the end of its error log."""
        try:
            return handle.result()
        except self._errors as exc:
            tail = "\n".join(str(exc).strip().splitlines()[-12:])
            raise RuntimeError(
                f"{self.name} job {handle.job_id} ({handle.state}) did not finish; stderr "
                f"{handle.paths.stderr}:\n{tail}"
            ) from None

    def describe(self, handle: Any) -> dict[str, Any]:
        return {"executor": self.name, "job_id": str(handle.job_id), "log": str(handle.paths.stdout)}

    def cancel(self, handles: Iterable[Any]) -> None:
        for h in handles:
            log.warning("cancelling %s job %s", self.name, h.job_id)
            try:
                h.cancel(check=False)
            except OSError as exc:  # scancel missing or failing: say so, go on with the others
                log.error("could not cancel job %s: %s", h.job_id, exc)

    def close(self) -> None:
        pass


def make_launcher(cfg: BenchConfig, n_slots: int) -> PoolLauncher | SubmititLauncher:
    """The launcher of ``cfg.executor`` for ``n_slots`` runs at once; submitit's job files go to
    ``<out>/jobs``.

    Raises:
        ValueError: submitit asked for and not installed, or SLURM settings it refuses.
    """
    if cfg.executor == "pool":
        return PoolLauncher(n_slots)
    return SubmititLauncher(
        cfg.executor,
        cfg.out_dir / "jobs",
        cfg.slurm,
        gpus_per_node=1 if cfg.device.startswith("cuda") else 0,
        poll_seconds=POLL_SECONDS[cfg.executor],
    )
