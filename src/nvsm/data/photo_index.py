"""The photo index of ``nvsm data photos``: one JSON object a line (file, box, label), parsed and
checked; the format is described in :mod:`nvsm.data.photos`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any

from nvsm.data.format import (
    DatasetError,
    ErrorPolicy,
    read_text_lines,
)
from nvsm.io import json_object_line
from nvsm.metrics import VIEWPOINTS

INDEX_FIELDS = (
    "file",
    "bbox",
    "viewpoint",
    "azimuth_deg",
    "elevation_deg",
    "theta_deg",
    "dataset",
    "width",
    "height",
    "id",
)


POSE_KEYS = ("azimuth_deg", "elevation_deg", "theta_deg")


@dataclass
class PhotoEntry:
    """One parsed index line (``line`` 1-based; angles of ``pose`` in radians)."""

    line: int
    file: str
    bbox: tuple[float, float, float, float] | None
    viewpoint: str | None
    pose: tuple[float, float, float] | None
    dataset: str
    width: int | None
    height: int | None
    id: str
    rest: dict[str, Any] = field(default_factory=dict)

    @property
    def label(self) -> str:
        return "pose" if self.pose is not None else ("viewpoint" if self.viewpoint is not None else "none")


def _finite(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def parse_index_line(text: str, line: int, where: str) -> PhotoEntry:
    """Parse one index line.

    Raises:
        DatasetError: not a JSON object, or a bad field; the message starts with ``where``.
    """
    d = json_object_line(text, where, "an index line", DatasetError)
    f = d.get("file")
    if not isinstance(f, str) or not f.strip():
        raise DatasetError(f"{where}: needs 'file', a non-empty path relative to the root")
    pp = PurePosixPath(f)
    if pp.is_absolute() or ".." in pp.parts or "\\" in f:
        raise DatasetError(f"{where}: file {f!r} must be a relative path inside the root (no '..', no absolute path)")
    box = d.get("bbox")
    if box is not None:
        if not isinstance(box, list) or len(box) != 4 or not all(_finite(v) for v in box):
            raise DatasetError(f"{where}: bbox must be null or 4 finite numbers [x0, y0, x1, y1], got {box!r}")
        if not (box[2] > box[0] and box[3] > box[1]):
            raise DatasetError(f"{where}: bbox {box} is empty (needs x1 > x0 and y1 > y0)")
        box = tuple(float(v) for v in box)
    vp = d.get("viewpoint")
    if vp is not None and vp not in VIEWPOINTS:
        raise DatasetError(f"{where}: viewpoint {vp!r} is not one of {list(VIEWPOINTS)} (or null)")
    given = [k for k in POSE_KEYS if d.get(k) is not None]
    pose = None
    if given:
        if len(given) != 3 or not all(_finite(d[k]) for k in POSE_KEYS):
            raise DatasetError(
                f"{where}: a pose needs all of {list(POSE_KEYS)} as finite numbers (degrees), got {given}"
            )
        if vp is not None:
            raise DatasetError(f"{where}: give a pose or a viewpoint, not both")
        a, e, t = (math.radians(float(d[k])) for k in POSE_KEYS)
        pose = (a % (2 * math.pi), e, math.atan2(math.sin(t), math.cos(t)))
    ds = d.get("dataset", "photos")
    if not isinstance(ds, str) or not ds:
        raise DatasetError(f"{where}: dataset must be a non-empty string, got {ds!r}")
    size = {}
    for k in ("width", "height"):
        v = d.get(k)
        if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v <= 0):
            raise DatasetError(f"{where}: {k} must be a positive integer, got {v!r}")
        size[k] = v
    rid = d.get("id", pp.stem)
    if not isinstance(rid, str) or not rid or "/" in rid or rid.startswith("."):
        raise DatasetError(f"{where}: id must be a non-empty string without '/', got {rid!r}")
    rest = {k: v for k, v in d.items() if k not in INDEX_FIELDS}
    return PhotoEntry(line, f, box, vp, pose, ds, size["width"], size["height"], rid, rest)


def read_index(path: str | Path, errors: ErrorPolicy | None = None) -> list[PhotoEntry]:
    """Read an index file; a bad line (or a repeated file) raises naming ``path:LINE`` or, with a
    ``skip`` policy, is dropped.

    Raises:
        DatasetError: a missing or unreadable index, or a bad line with a ``stop`` policy.
    """
    path = Path(path)
    errors = errors or ErrorPolicy("stop")
    out: list[PhotoEntry] = []
    seen: dict[str, int] = {}
    for k, text in enumerate(read_text_lines(path, "photo index"), 1):
        if not text.strip():
            continue
        try:
            e = parse_index_line(text, k, f"{path}:{k}")
            if e.file in seen:
                raise DatasetError(f"{path}:{k}: file {e.file!r} repeats line {seen[e.file]}")
            seen[e.file] = k
            out.append(e)
        except DatasetError as exc:
            errors.caught(exc)
    return out
