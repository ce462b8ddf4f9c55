"""The training engine: one owner of a training run's life, from the folder's lock to the last
checkpoint. A method plugs in *what to train on* (a :class:`Stage`) and nothing else.

An :class:`Engine`

1. checks the device, starts the process group under ``torchrun`` (:func:`nvsm.dist.init_from_env`)
   and opens and locks the run folder (:class:`nvsm.run.RunDir`: one process trains in a folder);
2. :meth:`~Engine.begin`: refuses a resumed run whose configuration changed, leaves a finished run
   alone, loads the checkpoint, and writes the resolved configuration (``config.json``, and the
   run file ``config.yaml`` when the method gives its sections) **at the start**, so that a running
   or killed run's folder says how it was made;
3. :meth:`~Engine.seed`: seeds Python's, NumPy's and torch's generators before the model is built;
4. :meth:`~Engine.setup`: takes the model, optimiser and gradient scaler the method built, restores
   them and every generator's state from the checkpoint (torch, CUDA, Python, NumPy, the
   ``GradScaler``; the stage's own generators through :meth:`Stage.load_state`), cuts the log back to
   the checkpoint and wraps the backbone for data-parallel training (:func:`nvsm.parallel.data_parallel`;
   ``None`` in one process);
5. :meth:`~Engine.run_units` (or :meth:`~Engine.end_unit` from a method's own loop): after each unit
   (an epoch, a step, an EM round) a log row, the time budget (rank 0's clock decides for every rank)
   and an atomic checkpoint holding every generator's state, at most every ``checkpoint_seconds`` and
   always after the last unit and when stopping.

A run stopped and resumed trains as the uninterrupted run: every random number a unit draws comes
from a generator saved in the checkpoint. Only rank 0 writes (:attr:`nvsm.run.RunDir.writes`).

Example (NeMo, :func:`nvsm.train.train`)::

    with Engine.open(out, log_name="log.jsonl", unit="epoch", device=cfg.device) as eng:
        if not eng.begin(resolved, parts=("train",), free=RESUME_FREE, target=cfg.epochs,
                         sections=run_file_sections(cfg), model=mcfg.to_dict(), seed=cfg.seed):
            return out                                   # already trained that far
        eng.seed(cfg.seed)
        model = PoseModel(mcfg)
        opt, scaler = build_optimizer(model, cfg)
        eng.setup(model, opt, scaler)
        stage = EpochStage(...)                          # what to train on: run_unit, state, load_state
        eng.run_units(stage, cfg.epochs)
"""

from __future__ import annotations

import contextlib
import logging
import random
import time
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
import yaml

from nvsm import dist
from nvsm.devices import check_device, peak_rss_mb
from nvsm.io import CheckpointError, write_text
from nvsm.parallel import data_parallel
from nvsm.run import RunDir, seed_everything
from nvsm.run_file import run_file_sections  # noqa: F401  (re-exported: what begin() writes)

log = logging.getLogger(__name__)

__all__ = [
    "Engine",
    "Stage",
    "generator_states",
    "parallel_info",
    "restore_generators",
    "run_file_sections",
    "write_run_file",
]


def parallel_info(seed: int) -> dict[str, Any]:
    """What a run's ``config.json`` records of a data-parallel launch (``{}`` in one process):
    ``{"world_size": N, "rank_seeds": [dist.rank_seed(seed, r) for r < N]}``. Every rank draws the
    global batch's random numbers from the run's ``seed`` (so N ranks reproduce one process); the
    derived per-rank seeds are those of anything a rank draws for itself alone."""
    n = dist.world_size()
    return {} if n == 1 else {"world_size": n, "rank_seeds": [dist.rank_seed(seed, r) for r in range(n)]}


def generator_states(device: torch.device | None = None, scaler: Any = None) -> dict[str, Any]:
    """The global generators' states a checkpoint keeps besides torch's (``torch_rng``,
    :meth:`nvsm.run.RunDir.save_checkpoint`): Python's ``random``, NumPy's legacy global generator,
    the CUDA generator of ``device`` (when it is a CUDA device) and the ``GradScaler``'s state (when
    there is one). All plain data and tensors (a checkpoint is loaded without running code)."""
    name, key, pos, has_gauss, gauss = np.random.get_state()
    out: dict[str, Any] = {
        "python_rng": random.getstate(),
        "numpy_rng": {
            "name": str(name),
            "key": torch.from_numpy(np.asarray(key, dtype=np.int64)),
            "pos": int(pos),
            "has_gauss": int(has_gauss),
            "cached_gaussian": float(gauss),
        },
    }
    if device is not None and device.type == "cuda":
        out["cuda_rng"] = torch.cuda.get_rng_state(device)
    if scaler is not None:
        out["scaler"] = scaler.state_dict()
    return out


def restore_generators(ck: Mapping[str, Any], device: torch.device | None = None, scaler: Any = None) -> None:
    """Set the generators :func:`generator_states` saved in ``ck`` (those it lacks are left:
    checkpoints from before they were saved resume as they always did).

    Raises:
        nvsm.io.CheckpointError: a saved state that does not fit (naming the entry).
    """
    try:
        if "python_rng" in ck:
            v, state, gauss = ck["python_rng"]
            random.setstate((v, tuple(state), gauss))
        if "numpy_rng" in ck:
            s = ck["numpy_rng"]
            key = s["key"].cpu().numpy().astype(np.uint32)  # cpu: NumPy's state (the checkpoint may map to CUDA)
            np.random.set_state((s["name"], key, s["pos"], s["has_gauss"], s["cached_gaussian"]))
        if "cuda_rng" in ck and device is not None and device.type == "cuda":
            torch.cuda.set_rng_state(ck["cuda_rng"].cpu(), device)  # cpu: set_rng_state takes a CPU byte tensor
        if "scaler" in ck and scaler is not None:
            scaler.load_state_dict(ck["scaler"])
    except (RuntimeError, ValueError, TypeError, KeyError, IndexError) as exc:
        raise CheckpointError(f"a generator state in the checkpoint does not fit ({exc}); use another --out") from None


def write_run_file(folder: str | Path, sections: Mapping[str, Any]) -> Path:
    """Write ``folder/config.yaml``: a run's nested settings ``sections`` (JSON values, in their
    order), what every run folder holds from its start (:meth:`Engine.begin`; a run without
    training units, :func:`nvsm.nvsm.fit_anchors`, before its work)."""
    Path(folder).mkdir(parents=True, exist_ok=True)
    text = yaml.safe_dump(dict(sections), sort_keys=False)
    return write_text(Path(folder) / "config.yaml", text, "run configuration")


class Stage(Protocol):
    """What a method trains on in one stage of a run: the engine calls :meth:`run_unit` once per
    unit (an epoch, a step, ...) and keeps :meth:`state` in every checkpoint."""

    def run_unit(self, engine: Engine, unit: int) -> dict[str, Any] | None:
        """Train unit ``unit`` (0-based) with ``engine.model`` / ``engine.optimizer`` /
        ``engine.net``; return the statistics of its log row, or ``None`` for no row."""
        ...

    def state(self) -> dict[str, Any]:
        """The stage's own generator states (checkpoint entries; plain data and tensors)."""
        ...

    def load_state(self, checkpoint: Mapping[str, Any]) -> None:
        """Restore what :meth:`state` saved from a checkpoint (entries absent in old checkpoints)."""
        ...


class Engine:
    """One training run's life (see the module docstring). Build it with :meth:`open`.

    Attributes:
        run: the run folder (:class:`nvsm.run.RunDir`).
        device: this process's device (``cuda:LOCAL_RANK`` under ``torchrun`` on CUDA).
        progress: whether the method shows progress bars (rank 0 only).
        max_minutes: the time budget (``None``: none); the run stops, saved, after the unit that
            passes it.
        checkpoint_seconds: least time between two checkpoints (``0``: after every unit).
        log: where the units' log lines go (the method's logger).
        checkpoint_in: the checkpoint the run resumes from (``None``: a fresh run).
        model, optimizer, scaler, net: what :meth:`setup` was given, and the data-parallel backbone.
        done: units finished so far.
    """

    def __init__(
        self,
        run: RunDir,
        device: torch.device,
        progress: bool = True,
        max_minutes: float | None = None,
        checkpoint_seconds: float = 30.0,
        logger: logging.Logger | None = None,
    ) -> None:
        self.run = run
        self.log = logger or log
        self.device = device
        self.progress = progress
        self.max_minutes = max_minutes
        self.checkpoint_seconds = checkpoint_seconds
        self.checkpoint_in: dict[str, Any] | None = None
        self.model: torch.nn.Module | None = None
        self.optimizer: torch.optim.Optimizer | None = None
        self.scaler: Any = None
        self.net: torch.nn.Module | None = None
        self.done = 0
        self._seconds_before = 0.0
        self._t0 = self._last_save = time.perf_counter()

    @classmethod
    @contextlib.contextmanager
    def open(
        cls,
        out: str | Path,
        what: str = "nvsm train",
        log_name: str = "log.jsonl",
        unit: str = "epoch",
        device: str = "cpu",
        progress: bool = True,
        max_minutes: float | None = None,
        checkpoint_seconds: float = 30.0,
        model_name: str = "model.pt",
        logger: logging.Logger | None = None,
    ) -> Iterator[Engine]:
        """Check ``device``, start the process group under ``torchrun`` and hold the run folder
        ``out`` while the block runs; every rank waits for rank 0 when the block ends. The units'
        log lines and the time budget's warning go to ``logger`` (the method's; ``nvsm.engine``).

        Raises:
            ValueError: ``out`` is a file, or ``device`` is not on this machine.
            nvsm.io.FolderInUseError: another process trains in ``out``.
        """
        if Path(out).exists() and not Path(out).is_dir():
            raise ValueError(f"--out: {out} is a file, not a run folder; choose another path")
        check_device(device)
        dev = dist.init_from_env(device)
        with RunDir.open(out, what, log_name=log_name, unit=unit, model_name=model_name) as run:
            yield cls(run, dev, progress, max_minutes, checkpoint_seconds, logger)
        dist.barrier()  # every rank returns once rank 0 has written the model

    @property
    def path(self) -> Path:
        return self.run.path

    @property
    def writes(self) -> bool:
        """Whether this process writes the folder (rank 0)."""
        return self.run.writes

    def begin(
        self,
        resolved: dict[str, Any],
        parts: Sequence[str],
        free: Sequence[str],
        target: int,
        defaults: Mapping[str, Mapping[str, Any]] | None = None,
        sections: dict[str, Any] | None = None,
        model: dict[str, Any] | None = None,
        seed: int = 0,
    ) -> bool:
        """Check a resumed run, load its checkpoint (:attr:`checkpoint_in`) and write the resolved
        configuration now, before training: ``config.json`` (``resolved``, the ``model``'s
        configuration, the data-parallel launch, :func:`parallel_info` of ``seed``) and, with
        ``sections`` (the run file's nested sections, :meth:`nvsm.config.RunConfig.to_dict`),
        ``config.yaml``.

        Returns:
            ``False`` when the run is already trained to ``target`` units (nothing is written).

        Raises:
            ValueError, nvsm.io.CheckpointError: as :meth:`nvsm.run.RunDir.resume`.
        """
        self.checkpoint_in = self.run.resume(resolved, parts, free, target, self.device, defaults)
        if self.run.finished:
            return False
        par = parallel_info(seed)
        self.run.write_config(
            {**resolved, **({"model": model} if model is not None else {}), **({"parallel": par} if par else {})}
        )
        if sections is not None and self.writes:
            write_run_file(self.path, sections)
        return True

    def seed(self, seed: int) -> None:
        """Seed Python's, NumPy's and torch's generators (the same on every rank)."""
        seed_everything(seed)

    def setup(
        self, model: torch.nn.Module, optimizer: torch.optim.Optimizer, scaler: Any = None, parallel: bool = True
    ) -> tuple[int, float]:
        """Take the run's model, optimiser and ``GradScaler`` (``None`` on the CPU), restore them and
        the generators from :attr:`checkpoint_in` (the log is cut back to it) and, with ``parallel``,
        wrap a :class:`~nvsm.model.PoseModel`'s backbone for data-parallel training (:attr:`net`).

        Returns:
            ``(units done, seconds trained before)``.

        Raises:
            nvsm.io.CheckpointError: the checkpoint does not fit the model.
        """
        self.model, self.optimizer, self.scaler = model, optimizer, scaler
        ck = self.checkpoint_in
        self.done, self._seconds_before = self.run.restore(ck, model, optimizer)
        if ck is not None:
            restore_generators(ck, self.device, scaler)
        self.net = data_parallel(model, self.device) if parallel else None
        self._t0 = self._last_save = time.perf_counter()
        return self.done, self._seconds_before

    def elapsed(self) -> float:
        """Seconds of training so far, those before a resume included."""
        return self._seconds_before + time.perf_counter() - self._t0

    def save(self, done: int, **extra: Any) -> Path:
        """Write ``checkpoint.pt`` now (atomic): the model, optimiser, ``done`` units, the seconds so
        far, every global generator's state (:func:`generator_states`) and ``extra`` entries."""
        if self.model is None or self.optimizer is None:
            raise RuntimeError("Engine.save: call setup() first")
        states = generator_states(self.device, self.scaler)
        path = self.run.save_checkpoint(self.model, self.optimizer, done, self.elapsed(), **states, **extra)
        self._last_save = time.perf_counter()
        return path

    def end_unit(
        self, done: int, row: dict[str, Any] | None, target: int, state: Mapping[str, Any] | None = None
    ) -> bool:
        """After unit ``done`` (1-based) of ``target``: log ``row`` (the unit, ``seconds`` and
        ``peak_rss_mb`` first, then the row's statistics, an INFO line for at most ~20 of them; a row
        that holds the unit's key is logged as it is, its line at DEBUG; ``None``: no row), check the
        time budget and checkpoint (with ``state``: the stage's generators) when due.

        Returns:
            Whether to stop now (the time budget is spent; the checkpoint is written).
        """
        secs = self.elapsed()
        if row is not None:
            whole = self.run.unit in row  # a row the method made whole (NVSM's rounds; it says them itself)
            if not whole:
                row = {self.run.unit: done, "seconds": round(secs, 1), "peak_rss_mb": peak_rss_mb(), **row}
            self.run.log_row(row)
            every = max(1, target // 20)  # at most ~20 INFO lines (hundreds of one-step epochs otherwise)
            level = logging.INFO if not whole and (done % every == 0 or done == target) else logging.DEBUG
            shown = {k: round(v, 4) if isinstance(v, float) else v for k, v in row.items()}
            self.log.log(level, "%s %d: %s", self.run.unit, done, shown)
        stop = self.max_minutes is not None and secs > 60 * self.max_minutes
        stop = bool(dist.broadcast_object(stop))  # rank 0's clock decides for every rank
        due = time.perf_counter() - self._last_save >= self.checkpoint_seconds
        if stop or done == target or due:
            self.save(done, **dict(state or {}))
        self.done = done
        if stop:
            self.log.warning("stopping after %.1f minutes (max_minutes=%s)", secs / 60, self.max_minutes)
        return stop

    def run_units(self, stage: Stage, target: int) -> bool:
        """Train ``stage`` from unit :attr:`done` to ``target`` (its generators restored from the
        checkpoint first); returns whether the time budget stopped it (after any unit, the last too)."""
        if self.checkpoint_in is not None:
            stage.load_state(self.checkpoint_in)
        for unit in range(self.done, target):
            row = stage.run_unit(self, unit)
            if self.end_unit(unit + 1, row, target, stage.state()):
                return True
        return False
