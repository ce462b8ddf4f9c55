"""Strict JSON files and JSON lines: NaN and infinities written as ``null``, atomic writes, readers
whose errors name the file (and the line).
"""

from __future__ import annotations

import json
import math
import pathlib
from pathlib import Path
from typing import Any

from nvsm.io.files import WriteError, write_text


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
