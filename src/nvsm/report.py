"""The provenance header of every results page: which command, data and machine made it.

``nvsm demo`` (``report.md``) and ``nvsm bench`` (``tables.md``) start their pages with
:func:`provenance_lines`, so that a page copied into the documentation says where its numbers come
from without anything typed by hand::

    - Command: `nvsm bench --config small`
    - Data: `data/synth` (source synthetic, format v1, content sha256 `2ab4c46c4d1b31bc...`)
    - Machine: 2 CPUs (x86_64), no GPU, torch 2.14.1

A machine is described from the dictionary :func:`nvsm.demo.machine` records (``cpus``,
``processor``, ``cuda``, ``torch``, ``torch_threads``); missing keys are left out.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

from nvsm.io import json_text, machine, write_json

__all__ = ["data_description", "machine_description", "provenance_lines", "stage_times"]


def machine_description(m: Mapping[str, Any]) -> str:
    """One line for a machine record, e.g. ``"2 CPUs (x86_64), no GPU, torch 2.14.1"``.

    The thread count is not part of it (runs of one machine may use different shares of it)."""
    parts = []
    if m.get("cpus"):
        parts.append(f"{m['cpus']} CPUs" + (f" ({m['processor']})" if m.get("processor") else ""))
    if "cuda" in m:
        parts.append(f"GPU {m['cuda']}" if m["cuda"] else "no GPU")
    if m.get("torch"):
        parts.append(f"torch {m['torch']}")
    return ", ".join(parts) if parts else "not recorded"


def data_description(path: str | Path) -> str:
    """``path`` in backticks, with the source, format version and content hash of its ``dataset.json``
    when it can be read (the hash identifies the data: two builds from one seed share it)."""
    path = Path(path)
    text = f"`{path}`"
    try:
        meta = json.loads((path / "dataset.json").read_text())
    except (OSError, ValueError):
        return text + " (no readable dataset.json there now)"
    if not isinstance(meta, dict):
        return text
    bits = []
    if meta.get("source"):
        bits.append(f"source {meta['source']}")
    if meta.get("version") is not None:
        bits.append(f"format v{meta['version']}")
    if isinstance(meta.get("content_sha256"), str):
        bits.append(f"content sha256 `{meta['content_sha256'][:16]}...`")
    return text + (f" ({', '.join(bits)})" if bits else "")


def provenance_lines(command: str, data: str | Path, machines: Iterable[Mapping[str, Any]]) -> list[str]:
    """The header lines (a markdown list, then a blank line): the command, the data and every
    distinct machine among ``machines`` (in the order first seen)."""
    seen: list[str] = []
    for m in machines:
        d = machine_description(m)
        if d not in seen:
            seen.append(d)
    return [
        f"- Command: `{command}`",
        f"- Data: {data_description(data)}",
        f"- Machine: {'; '.join(seen) if seen else 'not recorded'}",
        "",
    ]


def settings_lines(heading: str, seconds: Mapping[str, float], profile: Mapping[str, Any]) -> list[str]:
    """A report's closing section: ``## heading`` and a JSON block of this machine
    (:func:`nvsm.io.machine`), the seconds of each stage and the profile's settings."""
    block = json_text({"machine": machine(), "seconds": seconds, "profile": profile}, indent=2)
    return ["", f"## {heading}", "", "```", block, "```", ""]


def stage_times(path: str | Path) -> tuple[dict[str, float], Callable[[str, float], None]]:
    """A demo's stage seconds: those recorded in ``path`` (``times.json``; none when it is absent) and
    ``stage(name, t0)``, which adds ``time.perf_counter() - t0`` to stage ``name`` and rewrites the
    file atomically, so a resumed demo adds to the stages it had.

    Returns:
        ``(times, stage)``: the dict ``stage`` updates, and ``stage``.
    """
    path = Path(path)
    times: dict[str, float] = json.loads(path.read_text()) if path.exists() else {}

    def stage(name: str, t0: float) -> None:
        times[name] = round(times.get(name, 0.0) + time.perf_counter() - t0, 1)
        write_json(path, times, "stage times")

    return times, stage
