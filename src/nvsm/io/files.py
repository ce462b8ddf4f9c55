"""Atomic writes, writable folders, free space, and the clean-up of what a killed writer left.

A file is written into a temporary ``.NAME.tmp-PID`` beside its target, then renamed over it
(:func:`os.replace`), so a killed process or a full disk never leaves a half-written file where a good
one was; :func:`clean_temporaries` removes the temporaries of processes that no longer run.
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import shutil
from pathlib import Path

log = logging.getLogger("nvsm.io")  # the logger of the module these helpers came from: its name is in messages


class WriteError(OSError):
    """A file that could not be written (disk full, read-only folder, ...). The message names the
    file; nothing half-written is left in its place."""


def _tmp_path(path: Path) -> Path:
    return path.with_name(f".{path.name}.tmp-{os.getpid()}")


def write_text(path: str | Path, text: str, what: str = "file") -> Path:
    """Write ``text`` to ``path`` atomically (temporary file + :func:`os.replace`).

    Raises:
        WriteError: the write failed; ``path`` is left as it was.
    """
    path = Path(path)
    tmp = _tmp_path(path)
    try:
        with open(tmp, "w") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except OSError as exc:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise WriteError(
            f"{path}: could not write the {what} ({exc.strerror or exc}); free disk space or make the "
            "folder writable, then run again"
        ) from None
    return path


def check_writable(folder: str | Path, what: str = "output folder", need_bytes: int = 0) -> Path:
    """Make sure files can be written in ``folder`` (created if missing) before any work is done,
    by creating and removing a small file there, and that ``need_bytes`` are free there
    (:func:`check_free_space`).

    Raises:
        ValueError: ``folder`` is an existing file.
        WriteError: the folder cannot be created or written (read-only, no space, no permission).
    """
    import tempfile

    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise ValueError(f"{folder}: is a file, not a folder ({what}); choose another path")
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".nvsm-write-test-"):
            pass
    except OSError as exc:
        raise WriteError(
            f"{folder}: cannot write here ({exc.strerror or exc}); {what} must be a writable folder (nothing was done)"
        ) from None
    if need_bytes:
        check_free_space(folder, need_bytes, what)
    return folder


_TMP = re.compile(r"^\.(?P<name>.+)\.(?:tmp|old)-(?P<pid>\d+)$")


def clean_temporaries(folder: str | Path, names: tuple[str, ...] | None = None) -> list[Path]:
    """Remove the temporary files and folders a killed nvsm process left in ``folder``:
    ``.NAME.tmp-PID`` (and a dataset writer's ``.NAME.old-PID``) whose process ``PID`` no longer runs
    on this host (a running writer's are kept).

    Args:
        folder: where to look (not recursively).
        names: only temporaries of these target names (``None``: every one).

    Returns:
        What was removed.
    """
    folder = Path(folder)
    removed: list[Path] = []
    try:
        entries = list(folder.iterdir())
    except OSError:
        return removed
    for p in entries:
        m = _TMP.match(p.name)
        if not m or (names is not None and m.group("name") not in names):
            continue
        pid = int(m.group("pid"))
        if pid == os.getpid() or process_alive(pid):
            continue
        with contextlib.suppress(OSError):
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            else:
                p.unlink()
            removed.append(p)
            log.info("%s: removed what a killed process left", p)
    return removed


def process_alive(pid: int) -> bool:
    """Whether process ``pid`` runs on this host (one of another user counts as running)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def check_free_space(folder: str | Path, need_bytes: int, what: str = "output") -> None:
    """Refuse to start work whose output (about ``need_bytes``) cannot fit in ``folder``'s file system.

    Raises:
        WriteError: less than ``need_bytes`` free (naming the folder, what was needed and what is free).
    """
    folder = Path(folder)
    probe = folder
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    try:
        free = shutil.disk_usage(probe).free
    except OSError:
        return  # cannot tell: the write itself reports a full disk
    if free < need_bytes:
        raise WriteError(
            f"{folder}: the disk is full ({free} bytes free, the {what} needs about {need_bytes}); free disk space "
            "or choose another folder (nothing was done)"
        )
