"""Reading and writing the files of run folders safely: checkpoints, JSON lines, locks.

The package holds :mod:`~nvsm.io.files` (atomic writes, free space, clean-up after a kill),
:mod:`~nvsm.io.checkpoints`, :mod:`~nvsm.io.jsonfiles`, :mod:`~nvsm.io.locks` and
:mod:`~nvsm.io.received` (opening received files), :mod:`~nvsm.io.downloads`; every name is importable from ``nvsm.io``.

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
* :func:`download_timeout` bounds a download's wait for a server that stalls (``urllib`` and
  ``torch.hub`` set no timeout): :data:`DOWNLOAD_TIMEOUT` seconds to connect and for each read.
* :func:`clean_temporaries` removes what a killed writer left (``.NAME.tmp-PID`` of a process that
  no longer runs); :func:`check_free_space` finds a full disk before the work.
* Every JSON file nvsm writes is strict JSON (:func:`json_text`, :func:`write_json`): a missing number
  (NaN, such as the metrics of an empty group or the pose of an image that could not be read) is written
  as ``null``, never as the ``NaN`` that strict JSON readers (browsers, ``jq``, other languages) reject.
"""

from __future__ import annotations

from nvsm.io.checkpoints import SAFE_GLOBALS, CheckpointError, load_checkpoint, machine, save_checkpoint
from nvsm.io.downloads import DOWNLOAD_TIMEOUT, download_timeout, is_timeout
from nvsm.io.files import WriteError, check_free_space, check_writable, clean_temporaries, process_alive, write_text
from nvsm.io.jsonfiles import (
    append_jsonl,
    finite_or_none,
    json_default,
    json_object_line,
    json_text,
    read_json,
    read_jsonl,
    write_json,
)
from nvsm.io.locks import FolderInUseError, run_lock
from nvsm.io.received import MAX_FILE_BYTES, MAX_IMAGE_PIXELS, UnsafeFileError, check_regular, confined, open_regular

__all__ = [
    "DOWNLOAD_TIMEOUT",
    "download_timeout",
    "is_timeout",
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
    "machine",
    "SAFE_GLOBALS",
    "MAX_FILE_BYTES",
    "MAX_IMAGE_PIXELS",
]
