"""Opening files of received folders: regular files only, inside a root, of bounded size."""

from __future__ import annotations

import contextlib
import contextvars
import os
import stat
from collections.abc import Iterator
from pathlib import Path


class UnsafeFileError(ValueError):
    """A file a reader refuses to open: not a regular file (a FIFO, device, socket, folder), too
    large, or resolving outside the root it must lie in. The message names the file."""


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
