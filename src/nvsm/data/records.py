"""The dataset format's vocabulary: crop sizes, versions, sources and label kinds, the error type and
policy shared by readers and converters, safe names and paths, and one image's record
(:class:`Annotation`). The format itself is described in :mod:`nvsm.data.format`.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from nvsm.io import json_text
from nvsm.metrics import VIEWPOINTS
from nvsm.validate import SchemaError, check_record_fields

log = logging.getLogger("nvsm.data.format")  # the logger of the module this came from: its name is in messages


CROP_SIZES: dict[str, tuple[int, int]] = {
    # NeMo's per-category crop (H, W) at full scale (kp_list.py top_50_size_dict rounded to 32)
    "aeroplane": (320, 1024),
    "bicycle": (608, 608),
    "boat": (480, 1120),
    "bottle": (512, 736),
    "bus": (320, 800),
    "car": (256, 672),
    "chair": (544, 384),
    "diningtable": (320, 800),
    "motorbike": (512, 512),
    "sofa": (352, 736),
    "train": (256, 608),
    "tvmonitor": (480, 480),
}
"""NeMo's crop size ``(H, W)`` per category, at scale 1 (focal 3000, distance 5)."""


def crop_size(category: str, scale: float = 1.0, multiple: int = 8) -> tuple[int, int]:
    """The crop ``(H, W)`` of a category scaled by ``scale``, rounded to a multiple of ``multiple``
    (so that stride-8 feature maps tile it exactly).

    Raises:
        ValueError: an unknown category or a non-positive scale.
    """
    if category not in CROP_SIZES:
        raise ValueError(f"category: unknown {category!r}; known: {sorted(CROP_SIZES)}")
    if not scale > 0:
        raise ValueError(f"scale: must be positive, got {scale}")
    h, w = CROP_SIZES[category]
    return (
        max(multiple, int(round(h * scale / multiple)) * multiple),
        max(multiple, int(round(w * scale / multiple)) * multiple),
    )


FORMAT_NAME = "nvsm-dataset"


FORMAT_VERSION = 2
"""Written by :class:`DatasetWriter`; 2 added the record fields ``label`` and ``viewpoint``."""


READ_VERSIONS = (1, 2)
"""Versions :class:`Dataset` reads (a version-1 dataset holds pose records only)."""


SOURCES = ("synthetic", "procedural", "pascal3d", "kitti", "photos")


LABELS = ("pose", "viewpoint", "none")
"""Label kinds of a record: a full pose, a coarse viewpoint only, or nothing."""


class DatasetError(ValueError):
    """A dataset folder or record that does not follow the format (the message names the file)."""


def check_name(name: Any, what: str, where: str) -> str:
    """``name`` if it is a plain file or folder name (a record id, a category, a split): a non-empty
    string without ``/``, ``\\`` or NUL that is not ``.`` or ``..`` -- so that a path built from it
    stays in its folder.

    Raises:
        DatasetError: naming ``where`` and the bad name.
    """
    if not isinstance(name, str) or not name or name in (".", "..") or any(c in name for c in "/\\\0"):
        raise DatasetError(
            f"{where}: {what} {name!r} is not a plain name (no '/', '\\', '..'); refused, "
            "as a path made from it could reach outside the dataset"
        )
    return name


def check_relative(folder: Path, rel: Any, what: str, where: str) -> Path:
    """``folder / rel`` for a path ``rel`` from a record, if it stays inside ``folder``.

    Refused: an absolute path, and one that resolves (``..``, symbolic links) outside ``folder``.

    Raises:
        DatasetError: naming ``where`` (the record's file and line) and the path.
    """
    if not isinstance(rel, str) or not rel:
        raise DatasetError(f"{where}: {what} must be a path relative to {folder}, got {rel!r}")
    if Path(rel).is_absolute() or rel.startswith(("/", "\\")) or (len(rel) > 1 and rel[1] == ":"):
        raise DatasetError(
            f"{where}: {what} {rel!r} is an absolute path; records hold paths relative to their "
            f"split folder {folder} (refused, nothing read)"
        )
    path = folder / rel
    base = folder.resolve()
    if not path.resolve().is_relative_to(base):
        raise DatasetError(
            f"{where}: {what} {rel!r} resolves outside its split folder {folder} (refused, nothing read)"
        )
    return path


ON_ERROR = ("stop", "skip")


class ErrorPolicy:
    """What to do with bad input: ``stop`` raises :class:`DatasetError`; ``skip`` logs a warning
    naming the file and records the message in :attr:`skipped` (shared by the converters)."""

    def __init__(self, mode: str):
        if mode not in ON_ERROR:
            raise ValueError(f"on_error: must be one of {ON_ERROR}, got {mode!r}")
        self.mode = mode
        self.skipped: list[str] = []

    def __call__(self, message: str) -> None:
        if self.mode == "stop":
            raise DatasetError(message)
        log.warning("skipped: %s", message)
        self.skipped.append(message)

    def caught(self, exc: DatasetError) -> None:
        """Handle an error raised further down: re-raise it (``stop``) or log and count it."""
        if self.mode == "stop":
            raise exc
        self(str(exc))


@dataclass
class Annotation:
    """One image's record; see the module docstring for the meaning and units of each field."""

    id: str
    image: str
    category: str
    azimuth: float | None
    elevation: float | None
    theta: float | None
    distance: float
    focal: float
    principal: list[float]
    bbox: list[float]
    height: int
    width: int
    instance: str
    source: str
    occlusion_level: int = 0
    occlusion: float | None = None
    mask: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    label: str = "pose"
    viewpoint: str | None = None

    @property
    def has_pose(self) -> bool:
        """Whether the record carries a full pose (``label == "pose"``)."""
        return self.label == "pose"

    @property
    def pose(self) -> list[float]:
        """``[azimuth, elevation, theta, distance]`` (radians), the order of :data:`nvsm.geometry.POSE_FIELDS`.

        Raises:
            DatasetError: the record carries no pose (``label`` is ``"viewpoint"`` or ``"none"``).
        """
        if self.label != "pose":
            raise DatasetError(
                f"record {self.id}: carries no pose (label {self.label!r}); it cannot serve as a pose label"
            )
        return [self.azimuth, self.elevation, self.theta, self.distance]  # type: ignore[list-item]

    def to_json(self) -> str:
        d = dataclasses.asdict(self)
        if d["label"] == "pose":
            del d["label"]  # version-1 records, byte for byte
        if d["viewpoint"] is None:
            del d["viewpoint"]
        return json_text(d, sort_keys=True)

    @staticmethod
    def from_dict(d: dict[str, Any], where: str = "") -> Annotation:
        names = {f.name for f in dataclasses.fields(Annotation)}
        required = {
            f.name
            for f in dataclasses.fields(Annotation)
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        }  # type: ignore[misc]
        missing = required - d.keys()
        if missing:
            raise DatasetError(f"{where}: record lacks {sorted(missing)}")
        unknown = d.keys() - names
        if unknown:
            raise DatasetError(f"{where}: record has unknown fields {sorted(unknown)}")
        a = Annotation(**d)
        a.validate(where)
        return a

    def validate(self, where: str = "") -> None:
        """Check field types and the label kind's rules (see the module docstring).

        Raises:
            DatasetError: naming ``where`` and the offending field.
        """
        import math

        try:
            check_record_fields(vars(self), where)
        except SchemaError as exc:
            raise DatasetError(str(exc)) from None
        if self.label not in LABELS:
            raise DatasetError(f"{where}: label must be one of {LABELS}, got {self.label!r}")
        angles = ("azimuth", "elevation", "theta")
        if self.label == "pose":
            numbers: tuple[str, ...] = (*angles, "distance", "focal")
        else:
            numbers = ("distance", "focal")
            given = [k for k in angles if getattr(self, k) is not None]
            if given:
                raise DatasetError(
                    f"{where}: a record with label {self.label!r} must have null {list(angles)}, got values for {given}"
                )
        if self.label == "viewpoint":
            if self.viewpoint not in VIEWPOINTS:
                raise DatasetError(
                    f"{where}: label 'viewpoint' needs viewpoint in {list(VIEWPOINTS)}, got {self.viewpoint!r}"
                )
        elif self.viewpoint is not None:
            raise DatasetError(f"{where}: viewpoint is only allowed with label 'viewpoint' (label is {self.label!r})")
        for k in numbers:
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise DatasetError(f"{where}: {k} must be a finite number, got {v!r}")
        if self.distance <= 0 or self.focal <= 0:
            raise DatasetError(f"{where}: distance and focal must be positive")
        if len(self.principal) != 2 or len(self.bbox) != 4:
            raise DatasetError(f"{where}: principal needs 2 values and bbox 4")
        if self.source not in SOURCES:
            raise DatasetError(f"{where}: source must be one of {SOURCES}, got {self.source!r}")
