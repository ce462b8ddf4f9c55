"""Reading and writing the files of run folders safely: checkpoints, JSON lines, locks.

Everything nvsm reads from a run folder may come from someone else (a colleague's trained model, a
downloaded results folder), so:

* :func:`load_checkpoint` never runs code from a file: it loads with ``torch.load(weights_only=True)``,
  which rebuilds only tensors, numbers, strings and containers (and :class:`pathlib.PurePath`, which old
  run folders hold in their settings). A file that holds anything else -- a pickled object whose
  ``__reduce__`` would run a command -- is refused with :class:`CheckpointError` before any of it runs.
  So is a truncated or missing file. Every message names the file and says what to do.
* :func:`save_checkpoint` and :func:`write_text` write atomically (a temporary file beside the
  target, then :func:`os.replace`), so a killed process or a full disk never leaves a half-written
  file where a good one was; a failed write raises :class:`WriteError` naming the file.
* :func:`run_lock` lets one process at a time work in a folder (``nvsm train --out``, ``nvsm bench``).
* :func:`open_regular` is how readers of received folders open a file: only a regular file (never a
  FIFO, which would block the reader, a device or a socket), and inside :func:`confined` (or with
  ``root``) only one whose resolved path lies inside the root (a symbolic link leaving it is refused).
  :data:`MAX_IMAGE_PIXELS` and :data:`MAX_FILE_BYTES` bound what one image may cost to decode.
* :func:`clean_temporaries` removes what a killed writer left (``.NAME.tmp-PID`` of a process that
  no longer runs); :func:`check_free_space` finds a full disk before the work.
* Every JSON file nvsm writes is strict JSON (:func:`json_text`, :func:`write_json`): a missing number
  (NaN, such as the metrics of an empty group or the pose of an image that could not be read) is written
  as ``null``, never as the ``NaN`` that strict JSON readers (browsers, ``jq``, other languages) reject.
"""

from __future__ import annotations

import contextlib
import contextvars
import json
import logging
import math
import os
import pathlib
import re
import shutil
import socket
import stat
from collections.abc import Iterator
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

__all__ = [
    "CheckpointError",
    "WriteError",
    "FolderInUseError",
    "load_checkpoint",
    "save_checkpoint",
    "write_text",
    "append_jsonl",
    "json_text",
    "write_json",
    "finite_or_none",
    "check_writable",
    "read_json",
    "read_jsonl",
    "json_object_line",
    "json_default",
    "run_lock",
    "UnsafeFileError",
    "check_regular",
    "open_regular",
    "confined",
    "clean_temporaries",
    "check_free_space",
    "process_alive",
]


class CheckpointError(ValueError):
    """A checkpoint that cannot be loaded: missing, truncated, not a checkpoint, or holding objects
    other than tensors and plain data (which could run code). The message names the file."""


class WriteError(OSError):
    """A file that could not be written (disk full, read-only folder, ...). The message names the
    file; nothing half-written is left in its place."""


class UnsafeFileError(ValueError):
    """A file a reader refuses to open: not a regular file (a FIFO, device, socket, folder), too
    large, or resolving outside the root it must lie in. The message names the file."""


class FolderInUseError(ValueError):
    """A folder another running process holds (see :func:`run_lock`)."""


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


def _tmp_path(path: Path) -> Path:
    return path.with_name(f".{path.name}.tmp-{os.getpid()}")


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


def finite_or_none(obj: Any) -> Any:
    """``obj`` with every float that is not finite (NaN, +-infinity) replaced by ``None``, in nested
    dicts, lists and tuples (tuples become lists, as JSON writes them); anything else unchanged."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite_or_none(v) for v in obj]
    return obj


def json_text(obj: Any, *, indent: int | None = None, sort_keys: bool = False, default: Any = None) -> str:
    """``obj`` as strict JSON text (no trailing newline): NaN and infinities become ``null``
    (:func:`finite_or_none`), and :func:`json.dumps` runs with ``allow_nan=False``, so the text never
    holds ``NaN``/``Infinity``. Finite values give exactly :func:`json.dumps`'s text.

    Args:
        obj: dicts, lists, strings, numbers, booleans and ``None`` (``default`` converts the rest).
        indent, sort_keys: as for :func:`json.dumps`.
        default: as for :func:`json.dumps` (e.g. :func:`json_default` for settings holding paths).

    Raises:
        TypeError: a value JSON cannot hold (and ``default`` does not convert).
    """
    return json.dumps(finite_or_none(obj), indent=indent, sort_keys=sort_keys, default=default, allow_nan=False)


def write_json(
    path: str | Path,
    obj: Any,
    what: str = "file",
    *,
    indent: int | None = 2,
    sort_keys: bool = False,
    default: Any = None,
) -> Path:
    """Write ``obj`` as strict JSON (:func:`json_text`, then a newline) to ``path`` atomically
    (:func:`write_text`).

    Raises:
        TypeError: a value JSON cannot hold.
        WriteError: the write failed; ``path`` is left as it was.
    """
    return write_text(path, json_text(obj, indent=indent, sort_keys=sort_keys, default=default) + "\n", what)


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


def read_json(path: str | Path, what: str = "JSON file") -> Any:
    """The content of a JSON file.

    Raises:
        ValueError: the file is missing, unreadable or not JSON (naming the file).
    """
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"{path}: {what} not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: cannot read the {what} ({exc})") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: the {what} is not JSON ({exc}); restore it from a good copy") from None


def append_jsonl(path: str | Path, row: dict[str, Any], what: str = "log") -> None:
    """Append one JSON line to ``path`` (a run's log), strict JSON (:func:`json_text`).

    Raises:
        WriteError: the line could not be written (naming the file).
    """
    path = Path(path)
    try:
        with path.open("a") as fh:
            fh.write(json_text(row) + "\n")
    except OSError as exc:
        raise WriteError(
            f"{path}: could not write the {what} ({exc.strerror or exc}); free disk space or make the folder "
            "writable, then run again"
        ) from None


def json_object_line(
    text: str, where: str, what: str = "a line", error: type[Exception] = ValueError
) -> dict[str, Any]:
    """One line of a JSON-lines file (a dataset's ``annotations.jsonl``, a photo index) as a JSON object.

    Args:
        text: the line.
        where: ``FILE:LINE``, which every message starts with.
        what: what the line holds, with its article, for the message (``"a record"``).
        error: the exception to raise (:class:`nvsm.data.format.DatasetError` for datasets).

    Raises:
        error: the line is not JSON, or is JSON but not an object.
    """
    try:
        d = json.loads(text)
    except json.JSONDecodeError as exc:
        raise error(f"{where}: not JSON ({exc})") from None
    if not isinstance(d, dict):
        raise error(f"{where}: {what} must be a JSON object, got {type(d).__name__}")
    return d


def read_jsonl(path: str | Path) -> list[dict[str, Any]]:
    """The rows of a JSON-lines file (``[]`` when it does not exist).

    Raises:
        ValueError: a line that is not JSON (naming the file and line).
    """
    path = Path(path)
    if not path.exists():
        return []
    rows = []
    for i, line in enumerate(path.read_text().splitlines(), 1):
        if line.strip():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError as exc:
                raise ValueError(f"{path}:{i}: not JSON ({exc}); fix or delete the line") from None
    return rows


def json_default(o: Any) -> Any:
    """``default=`` for :func:`json.dumps` of settings: paths become strings.

    Raises:
        TypeError: anything else that JSON cannot hold.
    """
    if isinstance(o, pathlib.PurePath):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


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


# ------------------------------------------------------------------------------ reading received files

MAX_FILE_BYTES = 512 * 2**20
"""The largest file :func:`open_regular` opens for a reader with ``max_bytes`` unset (512 MiB)."""
MAX_IMAGE_PIXELS = 120_000_000
"""The most pixels an image may have to be decoded (about 11000 x 11000; a camera's photo has under
50 million). Decoding time grows with the pixel count, so this bounds it too."""

_ROOT: contextvars.ContextVar[Path | None] = contextvars.ContextVar("nvsm_read_root", default=None)

_KINDS = (
    (stat.S_ISFIFO, "FIFO (named pipe)"),
    (stat.S_ISCHR, "character device"),
    (stat.S_ISBLK, "block device"),
    (stat.S_ISSOCK, "socket"),
    (stat.S_ISDIR, "folder"),
)


@contextlib.contextmanager
def confined(root: str | Path) -> Iterator[Path]:
    """Within the block, :func:`open_regular` (and so every reader of nvsm's converters and datasets)
    opens only files whose resolved path lies inside ``root``."""
    token = _ROOT.set(Path(root).resolve())
    try:
        yield Path(root)
    finally:
        _ROOT.reset(token)


def _file_kind(mode: int) -> str | None:
    """What a non-regular file is (``None`` for a regular file)."""
    if stat.S_ISREG(mode):
        return None
    return next((name for test, name in _KINDS if test(mode)), "special file")


def check_regular(path: str | Path, what: str = "file", root: str | Path | None = None) -> os.stat_result:
    """``path``'s status, if a reader may open it: a regular file (symbolic links followed) that
    resolves inside ``root`` (or the :func:`confined` root; anywhere when there is none). Nothing is
    opened, so a FIFO cannot block here.

    Raises:
        FileNotFoundError: no such file.
        UnsafeFileError: a FIFO, device, socket or folder, or a path resolving outside the root
            (naming the file and, for a link, where it points).
    """
    path = Path(path)
    base = Path(root).resolve() if root is not None else _ROOT.get()
    st = os.stat(path)  # follows links; raises FileNotFoundError
    if base is not None:
        real = path.resolve()
        if not real.is_relative_to(base):
            raise UnsafeFileError(
                f"{path}: the {what} resolves to {real}, outside {base} (a link leaving the folder); refused, "
                "nothing read from it"
            )
    kind = _file_kind(st.st_mode)
    if kind is not None:
        raise UnsafeFileError(f"{path}: the {what} is a {kind}, not a regular file; refused, nothing read from it")
    return st


def open_regular(
    path: str | Path, what: str = "file", root: str | Path | None = None, max_bytes: int | None = MAX_FILE_BYTES
):
    """Open ``path`` for binary reading if :func:`check_regular` allows it and it holds at most
    ``max_bytes``. The file is opened non-blocking and checked again on the open descriptor, so one
    swapped for a FIFO in between does not block either.

    Returns:
        A binary file object (close it, e.g. ``with open_regular(...) as fh``).

    Raises:
        FileNotFoundError: no such file.
        UnsafeFileError: as :func:`check_regular`, or larger than ``max_bytes``.
        OSError: it cannot be opened.
    """
    st = check_regular(path, what, root)
    if max_bytes is not None and st.st_size > max_bytes:
        raise UnsafeFileError(
            f"{path}: the {what} holds {st.st_size} bytes, more than the {max_bytes} nvsm reads; refused"
        )
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    try:
        kind = _file_kind(os.fstat(fd).st_mode)
        if kind is not None:
            raise UnsafeFileError(f"{path}: the {what} is a {kind}, not a regular file; refused, nothing read from it")
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


# ------------------------------------------------------------------------------ kills and full disks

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
