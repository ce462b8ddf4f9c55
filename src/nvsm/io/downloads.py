"""Downloads that give up: a bounded wait for a server that stalls.

``urllib`` (and so ``torch.hub``, which downloads the detector's and the ResNet-50 backbone's
weights) sets no timeout of its own: behind a firewall that drops packets a download waits forever.
:func:`download_timeout` bounds it.
"""

from __future__ import annotations

import socket
from collections.abc import Iterator
from contextlib import contextmanager

__all__ = ["DOWNLOAD_TIMEOUT", "download_timeout", "is_timeout"]

DOWNLOAD_TIMEOUT = 60.0
"""Seconds a weights download (the detector's, the ResNet-50 backbone's) waits for the server: to
connect, and for each read; then it fails (:func:`download_timeout`)."""


@contextmanager
def download_timeout(seconds: float | None = None) -> Iterator[float]:
    """Run the block (a download through ``urllib``, such as torch.hub's, which sets no timeout of
    its own) with sockets that wait at most ``seconds`` (``None``: :data:`DOWNLOAD_TIMEOUT`) for
    the server to connect or send; yields the timeout. A stalled connection then raises
    ``TimeoutError`` (an ``OSError``; ``urllib.error.URLError`` while connecting).

    This sets the process's default socket timeout (``socket.setdefaulttimeout``) while the block
    runs and restores the previous one afterwards, errors included: sockets other threads open
    meanwhile get the timeout too.

    Raises:
        ValueError: a timeout that is not positive.
    """
    seconds = DOWNLOAD_TIMEOUT if seconds is None else float(seconds)
    if not seconds > 0:
        raise ValueError(f"download timeout: a positive number of seconds, got {seconds}")
    before = socket.getdefaulttimeout()
    socket.setdefaulttimeout(seconds)
    try:
        yield seconds
    finally:
        socket.setdefaulttimeout(before)


def is_timeout(exc: BaseException) -> bool:
    """Whether ``exc`` is a socket timeout (``TimeoutError``, or urllib's ``URLError`` wrapping one)."""
    return isinstance(exc, TimeoutError) or isinstance(getattr(exc, "reason", None), TimeoutError)
