"""Checkpoints: loaded without running code from the file, written atomically; the machine's description.

:func:`load_checkpoint` loads with ``torch.load(weights_only=True)`` (tensors, numbers, strings,
containers and :data:`SAFE_GLOBALS`); torch is imported on first use only.
"""

from __future__ import annotations

import contextlib
import os
import pathlib
import re
from pathlib import Path
from typing import Any

from nvsm.io.files import WriteError, _tmp_path


class CheckpointError(ValueError):
    """A checkpoint that cannot be loaded: missing, truncated, not a checkpoint, or holding objects
    other than tensors and plain data (which could run code). The message names the file."""


SAFE_GLOBALS = (pathlib.PosixPath, pathlib.WindowsPath, pathlib.PurePosixPath, pathlib.PureWindowsPath)
"""Classes besides torch's own that :func:`load_checkpoint` rebuilds: paths in saved settings
(``TrainConfig.data`` given as a :class:`~pathlib.Path`); building one runs no code of the file's."""


def load_checkpoint(
    path: str | Path, what: str = "checkpoint", map_location: Any = "cpu", keys: tuple[str, ...] = ()
) -> dict[str, Any]:
    """Load a checkpoint written by :func:`torch.save` without running any code from it.

    Args:
        path: the file.
        what: what the file is, for messages (e.g. ``"model"``, ``"run checkpoint"``).
        map_location: where tensors go (``"cpu"``, a :class:`torch.device`, ...).
        keys: entries the checkpoint must have.

    Returns:
        The checkpoint's dict.

    Raises:
        CheckpointError: the file is missing, truncated or not a torch checkpoint, holds pickled
            objects other than tensors and plain data (refused before any of them is built), or is
            not a dict, or lacks one of ``keys``. The message names the file and says what to do.
    """
    import pickle

    import torch

    path = Path(path)
    if not path.exists():
        raise CheckpointError(
            f"{path}: {what} not found; check the path (a run folder holds model.pt once training finished)"
        )
    if not path.is_file():
        raise CheckpointError(f"{path}: {what} is not a file")
    allow = getattr(torch.serialization, "safe_globals", None)  # torch >= 2.5; older ones rebuild no paths
    try:
        with allow(list(SAFE_GLOBALS)) if allow else contextlib.nullcontext():
            ck = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as exc:
        # name what the file wanted to build, never torch's advice on how to allow it
        found = re.search(r"GLOBAL ([\w.]+)", str(exc))
        detail = f"it asks for {found.group(1)}" if found else "an object of a kind torch does not rebuild safely"
        raise CheckpointError(
            f"{path}: refused: this {what} holds objects other than tensors and plain data, which could run code "
            f"when loaded ({detail}); nvsm never loads such files. Use a checkpoint written by nvsm, or retrain"
        ) from None
    except RuntimeError as exc:
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        if "PytorchStreamReader" in msg or "zip archive" in msg or "central directory" in msg:
            raise CheckpointError(
                f"{path}: {what} is truncated or damaged ({msg.split('. ')[0][:200]}); copy it again, or delete it "
                "and run `nvsm train` on the folder again (it goes on from what is left)"
            ) from None
        raise CheckpointError(f"{path}: cannot load {what} ({msg}); copy it again or retrain") from None
    except (OSError, EOFError, ValueError, TypeError, AttributeError, KeyError, IndexError) as exc:
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CheckpointError(
            f"{path}: not a readable {what} ({type(exc).__name__}: {msg[:200]}); copy it again or retrain"
        ) from None
    if not isinstance(ck, dict):
        raise CheckpointError(f"{path}: not an nvsm {what} (holds a {type(ck).__name__}, not a dict); retrain")
    missing = [k for k in keys if k not in ck]
    if missing:
        raise CheckpointError(
            f"{path}: not an nvsm {what} (lacks {missing}); delete it to start over, or use another folder"
        )
    return ck


def machine() -> dict[str, Any]:
    """A short description of the machine (for reports and results records): platform, processor,
    CPU count, torch's thread count and version, and the CUDA device's name (``None`` without one)."""
    import platform

    import torch  # kept local like the checkpoint helpers: the JSON/lock helpers need no torch

    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
    }


def save_checkpoint(obj: dict[str, Any], path: str | Path, what: str = "checkpoint") -> Path:
    """Write ``obj`` with :func:`torch.save` atomically: into a temporary file beside ``path``
    (flushed to disk), then renamed over it, so ``path`` always holds either the old or the new
    checkpoint.

    Raises:
        WriteError: the write failed (disk full, folder not writable); the temporary file is
            removed and ``path`` is left as it was.
    """
    import torch

    path = Path(path)
    tmp = _tmp_path(path)
    try:
        with open(tmp, "wb") as fh:
            torch.save(obj, fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except (OSError, RuntimeError) as exc:
        with contextlib.suppress(OSError):
            tmp.unlink()
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise WriteError(
            f"{path}: could not write the {what} ({msg[:200]}); free disk space or make the folder "
            f"writable, then run again (the previous {what}, if any, is kept)"
        ) from None
    return path
