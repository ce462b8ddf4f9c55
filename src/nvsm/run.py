"""The run folder: one owner for everything a training run keeps on disk.

A run folder holds

* ``config.json``: the resolved configuration (every setting, defaults included, plus what the
  method derived from the data: image ids, pool size, schedule, the model's configuration);
* ``checkpoint.pt``: the latest resumable state, one schema for every method
  (:data:`CHECKPOINT_KEYS`): ``{"format", "state", "optimizer", "done", "unit", "torch_rng",
  "seconds", ...}`` where ``done`` counts finished ``unit``\\s (``"epoch"`` for NeMo, ``"round"``
  for NVSM) and a method may add entries (NVSM's ``warmed_up``);
* a JSON-lines log (``log.jsonl``; NVSM: ``em_log.jsonl``), one row per finished unit; on resuming
  it is cut back to the checkpoint (checkpoints may lag the log), and a run without a checkpoint
  starts with a fresh one;
* ``model.pt`` (the final model, written by the method) and whatever else the method writes.

:class:`RunDir` is the folder's part of a run's life: it holds the folder's lock
(:func:`nvsm.io.run_lock`), refuses to resume a run whose configuration changed (outside the
settings a resumed run may change, such as how long and where it trains), tells a finished run,
writes the configuration, the log rows and the checkpoints atomically (:func:`nvsm.io.save_checkpoint`)
and seeds the random generators. Checkpoints written before this schema (NeMo's
``epoch``/``train_seconds``, NVSM's ``round``/``seconds``) are read too. Methods do not drive it
themselves: :class:`nvsm.engine.Engine` (one engine per training run) opens it, and a method plugs
into the engine what it trains on (``docs/adding-a-method.md``).

Under ``torchrun`` (:mod:`nvsm.dist`) only rank 0 holds the lock and writes: the other ranks get a
read-only view of the folder (:attr:`RunDir.writes` false: they read the configuration and the
checkpoint, and the writing methods do nothing), once rank 0 holds the lock (a refusal reaches every
rank). A checkpoint holds the global state only, so a run resumes under any number of processes.
"""

from __future__ import annotations

import contextlib
import json
import logging
import random
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from nvsm import dist
from nvsm.io import (
    CheckpointError,
    append_jsonl,
    clean_temporaries,
    json_default,
    json_text,
    load_checkpoint,
    read_json,
    read_jsonl,
    run_lock,
    save_checkpoint,
    write_text,
)
from nvsm.validate import check_checkpoint, check_finite_state, check_run_config
from nvsm.version import __version__

log = logging.getLogger(__name__)

__all__ = ["CHECKPOINT_FORMAT", "CHECKPOINT_KEYS", "RunDir", "check_resumable", "seed_everything"]

CHECKPOINT_FORMAT = 2
"""Version of the checkpoint schema (1: the per-method schemas before :class:`RunDir`)."""
CHECKPOINT_KEYS = ("format", "state", "optimizer", "done", "unit", "torch_rng", "seconds")
"""What every run checkpoint (``checkpoint.pt``) holds."""
_LEGACY = {"epoch": ("epoch", "train_seconds"), "round": ("round", "seconds")}
"""Per unit: the ``done`` and ``seconds`` keys of checkpoints from before :data:`CHECKPOINT_FORMAT` 2."""


def seed_everything(seed: int) -> None:
    """Seed Python's, NumPy's and torch's global generators with ``seed``."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def check_resumable(
    out: Path,
    old: dict[str, Any],
    new: dict[str, Any],
    parts: Sequence[str],
    free: Sequence[str],
    defaults: Mapping[str, Mapping[str, Any]] | None = None,
) -> None:
    """Refuse to resume ``out`` when a part of its saved configuration (``old``, from
    ``config.json``) differs from ``new`` in any setting outside ``free``.

    A setting that ``old`` lacks (the run was made by a version of nvsm before the setting existed)
    counts as unchanged when ``new`` holds its default, ``defaults[part][name]``
    (:func:`nvsm.settings.defaults_of`): such a run trained as the default does.

    Raises:
        ValueError: naming the part and the settings that differ.
    """
    for part in parts:
        a = {k: v for k, v in old.get(part, {}).items() if k not in free}
        b = {k: v for k, v in _plain(new[part]).items() if k not in free}
        if defaults and part in defaults:
            dflt = _plain({k: v for k, v in defaults[part].items() if k in b and k not in a})
            b = {k: v for k, v in b.items() if not (k in dflt and dflt[k] == v)}
        if a != b:
            diff = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
            raise ValueError(f"{out}: holds a run with a different configuration ({part}: {diff}); use another --out")


def _plain(obj: Any) -> Any:
    """``obj`` as it reads back from a JSON file (tuples become lists, paths strings, ...)."""
    return json.loads(json_text(obj, default=json_default))


class RunDir:
    """A run folder (see the module docstring). Build it with :meth:`open`, which holds the lock.

    Attributes:
        path: the folder.
        log_name: the log file's name (``log.jsonl``, NVSM's ``em_log.jsonl``).
        unit: what ``done`` counts: ``"epoch"`` or ``"round"`` (also the log rows' key).
        finished: set by :meth:`resume` when the run is already trained as far as asked.
        writes: whether this process writes the folder (rank 0; always in one process).
        model_name: the final model's file (``model.pt``; the classifiers' ``classifier.pt``), whose
            presence with enough units done makes a run finished.
    """

    def __init__(
        self,
        path: str | Path,
        log_name: str = "log.jsonl",
        unit: str = "epoch",
        writes: bool = True,
        model_name: str = "model.pt",
    ) -> None:
        self.path = Path(path)
        self.log_name = log_name
        self.unit = unit
        self.finished = False
        self.writes = writes
        self.model_name = model_name

    @classmethod
    @contextlib.contextmanager
    def open(
        cls,
        path: str | Path,
        what: str = "nvsm train",
        log_name: str = "log.jsonl",
        unit: str = "epoch",
        model_name: str = "model.pt",
    ) -> Iterator[RunDir]:
        """Hold the run folder ``path`` (created if missing) for this process while the block runs.

        Under a process group, rank 0 takes the lock and tells the other ranks whether it could
        (a collective: every rank calls :meth:`open`); they then get a read-only view
        (:attr:`writes` false) and never touch the folder's files.

        Raises:
            ValueError: ``path`` is a file.
            nvsm.io.FolderInUseError: another process holds the folder.
            RuntimeError: (ranks other than 0) rank 0 could not open the folder.
        """
        path = Path(path)
        if not dist.is_distributed():
            if path.exists() and not path.is_dir():
                raise ValueError(f"--out: {path} is a file, not a run folder; choose another path")
            with run_lock(path, what):
                clean_temporaries(path)  # what a killed writer left (.checkpoint.pt.tmp-PID, ...)
                yield cls(path, log_name, unit, model_name=model_name)
            return
        if not dist.is_main():
            refused = dist.broadcast_object(None)
            if refused is not None:
                raise RuntimeError(f"{path}: rank 0 could not open the run folder: {refused}")
            yield cls(path, log_name, unit, writes=False, model_name=model_name)
            return
        with contextlib.ExitStack() as stack:
            try:
                if path.exists() and not path.is_dir():
                    raise ValueError(f"--out: {path} is a file, not a run folder; choose another path")
                stack.enter_context(run_lock(path, what))
                clean_temporaries(path)
            except Exception as exc:
                dist.broadcast_object(str(exc) or type(exc).__name__)
                raise
            dist.broadcast_object(None)
            yield cls(path, log_name, unit, model_name=model_name)

    @property
    def config_path(self) -> Path:
        return self.path / "config.json"

    @property
    def checkpoint_path(self) -> Path:
        return self.path / "checkpoint.pt"

    @property
    def log_path(self) -> Path:
        return self.path / self.log_name

    def resume(
        self,
        resolved: dict[str, Any],
        parts: Sequence[str],
        free: Sequence[str],
        target: int,
        device: torch.device | str = "cpu",
        defaults: Mapping[str, Mapping[str, Any]] | None = None,
    ) -> dict[str, Any] | None:
        """Check a resumed run and load its checkpoint.

        Args:
            resolved: the run's resolved configuration (JSON-able; its ``parts`` are compared).
            parts: the parts of ``resolved`` a resumed run must keep.
            free: settings inside those parts that may change on resuming.
            target: the number of units this call trains to (sets :attr:`finished`).
            device: where the checkpoint's tensors go.
            defaults: per part, the settings' defaults: a setting the saved configuration lacks
                (added to nvsm after the run was made) is unchanged when it is at its default.

        Returns:
            The checkpoint in :data:`CHECKPOINT_KEYS`'s schema, or ``None`` when there is none.

        Raises:
            ValueError: the saved configuration differs (:func:`check_resumable`), or the run holds
                more units than ``target`` without a final model.
            nvsm.io.CheckpointError: a damaged or unsafe checkpoint.
        """
        if self.config_path.exists() and self.checkpoint_path.exists():
            old = check_run_config(
                read_json(self.config_path, "run configuration"),
                str(self.config_path),
                parts,
                {p: set(_plain(resolved[p])) for p in parts if isinstance(resolved.get(p), dict)},
            )
            check_resumable(self.path, old, resolved, parts, free, defaults)
        ck = self.load_checkpoint(device) if self.checkpoint_path.exists() else None
        self.finished = ck is not None and self._finished(int(ck["done"]), target)
        return ck

    def load_checkpoint(self, device: torch.device | str = "cpu") -> dict[str, Any]:
        """``checkpoint.pt`` in the current schema (one of the legacy schemas is converted).

        Raises:
            nvsm.io.CheckpointError: missing, damaged, unsafe or lacking an entry.
        """
        legacy_done, legacy_secs = _LEGACY.get(self.unit, ("done", "seconds"))
        ck = load_checkpoint(
            self.checkpoint_path, "run checkpoint", map_location=device, keys=("state", "optimizer", "torch_rng")
        )
        if ck.get("format") != CHECKPOINT_FORMAT:
            if legacy_done not in ck:
                raise CheckpointError(
                    f"{self.checkpoint_path}: run checkpoint lacks {legacy_done!r} (nor is it a "
                    f"format-{CHECKPOINT_FORMAT} checkpoint); it is not from this kind of run: use another --out"
                )
            ck = {
                **{k: v for k, v in ck.items() if k not in (legacy_done, legacy_secs)},
                "format": CHECKPOINT_FORMAT,
                "done": ck[legacy_done],
                "unit": self.unit,
                "seconds": ck.get(legacy_secs, 0.0),
            }
        check_checkpoint(ck, str(self.checkpoint_path), self.unit)
        return ck

    def _finished(self, done: int, target: int) -> bool:
        """Whether the run (``done`` units in its checkpoint) is finished for a call asking for
        ``target``: it has its final model (:attr:`model_name`, ``model.pt``) and ``done >= target``;
        nothing is changed then.

        Raises:
            ValueError: ``done > target`` without a final model.
        """
        unit = f"{self.unit}s"
        if done < target:
            return False
        if (self.path / self.model_name).exists():
            log.info(
                "%s: already trained for %d %s (asked for %d); nothing to do (ask for more %s to continue)",
                self.path,
                done,
                unit,
                target,
                unit,
            )
            return True
        if done > target:
            raise ValueError(
                f"{self.path}: holds a run of {done} {unit}, more than the {target} asked for; "
                f"ask for at least {done} or use another --out"
            )
        return False

    def seed(self, seed: int) -> None:
        """Seed the global generators (:func:`seed_everything`) before the model is built."""
        seed_everything(seed)

    def restore(
        self, ck: dict[str, Any] | None, model: torch.nn.Module, optimizer: torch.optim.Optimizer
    ) -> tuple[int, float]:
        """Load a checkpoint's model, optimiser and torch RNG state (none: a fresh run) and cut the log
        back to it (a fresh log without one). Returns ``(units done, seconds trained before)``."""
        done, seconds = 0, 0.0
        if ck is not None:
            try:
                model.load_state_dict(ck["state"])
                optimizer.load_state_dict(ck["optimizer"])
                torch.set_rng_state(ck["torch_rng"].cpu())
            except (RuntimeError, ValueError, TypeError, KeyError, IndexError) as exc:
                raise CheckpointError(
                    f"{self.checkpoint_path}: does not fit this run's model ({' '.join(str(exc).split())[:300]}); "
                    "delete it to start over, or use another --out"
                ) from None
            done, seconds = int(ck["done"]), float(ck["seconds"])
            log.info("resuming %s after %s %d", self.path, self.unit, done)
        self.truncate_log(done)
        return done, seconds

    def truncate_log(self, done: int) -> list[dict[str, Any]]:
        """Keep the log rows of units ``<= done`` (none: the log file is removed); returns them
        (a read-only view only reads them)."""
        rows = [row for row in read_jsonl(self.log_path) if row[self.unit] <= done] if done > 0 else []
        if not self.writes:
            return rows
        if rows:
            write_text(self.log_path, "".join(json_text(row) + "\n" for row in rows), "log")
        else:
            self.log_path.unlink(missing_ok=True)
        return rows

    def read_log(self) -> list[dict[str, Any]]:
        """The log's rows."""
        return read_jsonl(self.log_path)

    def log_row(self, row: dict[str, Any]) -> None:
        """Append one row (it holds the :attr:`unit` key) to the log (nothing in a read-only view)."""
        if self.writes:
            append_jsonl(self.log_path, row)

    def write_config(self, resolved: dict[str, Any]) -> Path:
        """Write the resolved configuration as ``config.json`` (nothing in a read-only view)."""
        if not self.writes:
            return self.config_path
        resolved = {**resolved, "nvsm_version": __version__}  # a later nvsm can say which one made the run
        return write_text(
            self.config_path, json_text(resolved, indent=2, default=json_default) + "\n", "run configuration"
        )

    def save_checkpoint(
        self, model: torch.nn.Module, optimizer: torch.optim.Optimizer, done: int, seconds: float, **extra: Any
    ) -> Path:
        """Write ``checkpoint.pt`` atomically: the model and optimiser state, ``done`` units, the torch
        RNG state, ``seconds`` of training so far and ``extra`` entries (nothing in a read-only view).

        Raises:
            nvsm.io.WriteError: the write failed (the previous checkpoint is kept).
        """
        if not self.writes:
            return self.checkpoint_path
        check_finite_state(model.state_dict(), f"{self.path}: {self.unit} {done}")
        ck = {
            "format": CHECKPOINT_FORMAT,
            "state": model.state_dict(),
            "optimizer": optimizer.state_dict(),
            "done": int(done),
            "unit": self.unit,
            "torch_rng": torch.get_rng_state(),
            "seconds": float(seconds),
            **extra,
        }
        return save_checkpoint(ck, self.checkpoint_path, "run checkpoint")
