"""One process at a time in a folder: :func:`run_lock` (a lock file holding the holder's process id,
start time and host; a stale one of this host is taken over).
"""

from __future__ import annotations

import contextlib
import logging
import os
import socket
from collections.abc import Iterator
from pathlib import Path

from nvsm.io.files import write_text

log = logging.getLogger("nvsm.io")  # the logger of the module these helpers came from: its name is in messages


class FolderInUseError(ValueError):
    """A folder another running process holds (see :func:`run_lock`)."""


def _process_start(pid: int) -> str | None:
    """The start time of process ``pid`` (Linux ``/proc``; ``None`` where unknown)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        return stat.rsplit(")", 1)[1].split()[19]
    except (OSError, IndexError):
        return None


def _holder(lock: Path) -> tuple[int, str]:
    """The live process that holds ``lock`` and its host: ``(pid, host)``, or ``(0, "")`` when it is
    free or stale. A lock written on another host (a cluster job on another node) cannot be checked
    from here and counts as held."""
    try:
        fields = lock.read_text().split()
        pid = int(fields[0]) if fields else 0
    except (OSError, ValueError):
        return 0, ""
    host = fields[2] if len(fields) > 2 else ""
    if host and host != socket.gethostname():
        return (pid, host) if pid > 0 else (0, "")
    if pid <= 0 or pid == os.getpid():
        return 0, ""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return 0, ""
    except PermissionError:
        pass  # alive, another user's
    started = _process_start(pid)
    if len(fields) > 1 and fields[1] != "-" and started is not None and fields[1] != started:
        return 0, ""  # the id was reused by a newer process
    return pid, host


@contextlib.contextmanager
def _folder_mutex(folder: Path) -> Iterator[None]:
    """Serialise lock take-overs of processes in ``folder`` (``flock`` on the folder itself)."""
    try:
        import fcntl
    except ImportError:  # not POSIX
        yield
        return
    fd = os.open(folder, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


@contextlib.contextmanager
def run_lock(folder: str | Path, what: str = "nvsm train", name: str = "nvsm.lock") -> Iterator[Path]:
    """Hold ``folder`` for this process while the block runs.

    The lock is the file ``folder/name`` holding the holder's process id, its start time and its
    host; it is removed when the block ends. A lock left by a process of this host that no longer
    runs (killed) is taken over; one of another host (a cluster node) is respected, since it cannot
    be checked from here. ``folder`` is created if missing (and removed again if the block left it empty).

    Args:
        folder: the folder to hold (a run folder, a bench output folder).
        what: the command, for the message (``"nvsm train"``).
        name: the lock file's name.

    Yields:
        The lock file's path.

    Raises:
        FolderInUseError: another running process holds the folder (the message gives its pid).
    """
    folder = Path(folder)
    created = not folder.exists()
    folder.mkdir(parents=True, exist_ok=True)
    lock = folder / name
    with _folder_mutex(folder):
        pid, host = _holder(lock) if lock.exists() else (0, "")
        if pid:
            where = f"process {pid} on host {host}" if host and host != socket.gethostname() else f"process {pid}"
            raise FolderInUseError(
                f"{folder}: in use by another `{what}` ({where}); wait for it to finish or "
                f"stop it (if it is gone, delete {lock})"
            )
        if lock.exists():
            log.info("%s: taking over a stale lock", lock)
        started = _process_start(os.getpid()) or "-"
        write_text(lock, f"{os.getpid()} {started} {socket.gethostname()}\n", "lock file")
    try:
        yield lock
    finally:
        with contextlib.suppress(OSError):
            if lock.read_text().split()[:1] == [str(os.getpid())]:
                lock.unlink()
        if created:
            with contextlib.suppress(OSError):
                folder.rmdir()  # only if empty: a call refused before any work leaves nothing behind
