"""The one on-disk dataset format that every source is converted into.

Layout (documented in docs/data-format.md too)::

    <root>/
      dataset.json                  format, version, source, categories and splits with counts,
                                    generator settings, content hash
      <category>/<split>/
        annotations.jsonl           one JSON record per image (below), sorted by id
        images/<id>.png|.jpg        the NeMo-normalised crop
        masks/<id>.png              optional: 255 where the object is visible (synthetic data)

Each record (:class:`Annotation`) holds, for its crop:

==================  =========================================================================
``id``              unique within the category and split
``image``           path relative to the split folder
``category``        e.g. ``"car"``
``azimuth``         radians, PASCAL3D+ convention (see :mod:`nvsm.geometry`); ``null`` unless ``label`` is ``"pose"``
``elevation``       radians; ``null`` unless ``label`` is ``"pose"``
``theta``           radians, in-plane rotation; ``null`` unless ``label`` is ``"pose"``
``distance``        camera distance for this crop (5 after crop normalisation)
``focal``           focal length of this crop in pixels (3000 x the crop's scale factor)
``principal``       ``[u, v]`` pixels: where the object origin projects in the crop
``bbox``            ``[x0, y0, x1, y1]`` pixels in the crop (may extend past the border)
``height, width``   crop size in pixels
``occlusion_level`` 0 none; synthetic/OccludedPASCAL3D+: 1 20-40%, 2 40-60%, 3 60-80% of the object
                    covered; KITTI: its own 0 fully visible, 1 partly, 2 largely occluded
``occlusion``       the measured occluded fraction of the object's area, or ``null``
``instance``        the object instance (CAD model, car model, KITTI track) -- splits are by instance
``source``          ``"synthetic"``, ``"procedural"``, ``"pascal3d"``, ``"kitti"`` or ``"photos"``
``label``           what the record is labelled with (:data:`LABELS`): ``"pose"`` (azimuth, elevation,
                    theta), ``"viewpoint"`` (only a coarse viewpoint, in ``viewpoint``) or ``"none"``
                    (unlabelled); absent means ``"pose"`` (format version 1 had only pose records)
``viewpoint``       with ``label == "viewpoint"``: one of :data:`nvsm.metrics.VIEWPOINTS` (45-degree
                    azimuth bins centred on front 0, front_left 45, ..., front_right 315); else absent
``mask``            optional mask path relative to the split folder
``extra``           source-specific fields (truncation, difficult, KITTI's raw label, ...)
==================  =========================================================================

Records of every label kind share the crop fields (``distance``, ``focal``, ``principal``, ``bbox``,
size): a crop without a pose is still normalised, only its angles are unknown. :attr:`Annotation.pose`
raises :class:`DatasetError` on a record without a pose, so no code can train on a label that is
not there. ``label`` and ``viewpoint`` are written only when they differ from ``"pose"`` and
``null``, so pose-only datasets are byte-identical to version 1; readers accept versions
:data:`READ_VERSIONS` (1 and 2), the writer writes :data:`FORMAT_VERSION` (2).

Writing is atomic: :class:`DatasetWriter` builds the dataset in a temporary folder beside the target
and renames it into place only when everything was written, so a failed or interrupted run never
leaves a half-made dataset where a good one is expected.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import logging
import os
import shutil
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from nvsm.io import (
    MAX_IMAGE_PIXELS,
    UnsafeFileError,
    clean_temporaries,
    confined,
    json_object_line,
    json_text,
    open_regular,
    process_alive,
)
from nvsm.metrics import VIEWPOINTS
from nvsm.validate import SchemaError, check_dataset_meta, check_record_fields

log = logging.getLogger(__name__)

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


def open_image(path: Path, exif_orientation: bool = False, root: Path | None = None):
    """Decode an image fully as RGB (a truncated file fails here, not later).

    Only a regular file is opened (:func:`nvsm.io.open_regular`: a FIFO, device or socket is refused
    without blocking; with ``root``, or inside :func:`nvsm.io.confined`, only one that resolves inside
    it), and only one of at most :data:`nvsm.io.MAX_IMAGE_PIXELS` pixels is decoded.

    Args:
        path: the image file.
        exif_orientation: turn the image as its EXIF ``Orientation`` tag says (phone photos are often
            stored sideways with such a tag; viewers show them turned, so boxes drawn on them refer to
            the turned image). Off by default: dataset images are used as stored.
        root: the folder the file must lie in (``None``: the :func:`~nvsm.io.confined` one, if any).

    Raises:
        DatasetError: a missing, unreadable, refused or too large image, naming the file.
    """
    from PIL import Image, ImageOps

    try:
        with open_regular(path, "image", root) as fh, Image.open(fh) as im:
            if im.width * im.height > MAX_IMAGE_PIXELS:
                raise DatasetError(
                    f"{path}: image is {im.width}x{im.height}, more than the {MAX_IMAGE_PIXELS} pixels nvsm decodes"
                )
            im.load()  # decode now: a truncated file raises here
            return (ImageOps.exif_transpose(im) if exif_orientation else im).convert("RGB")
    except FileNotFoundError:
        raise DatasetError(f"{path}: image not found") from None
    except UnsafeFileError as exc:
        raise DatasetError(str(exc)) from None
    except (OSError, SyntaxError, ValueError, Image.DecompressionBombError) as exc:
        if isinstance(exc, DatasetError):
            raise
        raise DatasetError(f"{path}: cannot read image ({exc})") from exc


def open_photo(path: Path):
    """Open a photograph upright, as viewers show it: :func:`open_image` turned as the file's EXIF
    ``Orientation`` tag says (a phone photo stored sideways with tag 6 comes out upright; a photo
    without the tag as stored). The one way ``nvsm predict`` (:func:`nvsm.api.as_pil`) and ``nvsm data
    photos`` (:mod:`nvsm.data.photos`) read photo files, so boxes and sizes mean the same in both.

    Returns:
        An RGB ``PIL.Image`` of the upright photo (``width x height`` as viewers show it).

    Raises:
        DatasetError: a missing or unreadable image, naming the file.
    """
    return open_image(path, exif_orientation=True)


def read_text_lines(path: Path, what: str, root: Path | None = None) -> list[str]:
    """The lines of a UTF-8 text file, opened by :func:`nvsm.io.open_regular` (a regular file, inside
    ``root`` or the :func:`~nvsm.io.confined` root when there is one).

    Raises:
        DatasetError: a missing, refused or unreadable file (not UTF-8), naming the file and ``what``
            it is (e.g. ``"label file"``).
    """
    try:
        with open_regular(path, what, root) as fh:
            return fh.read().decode("utf-8").splitlines()
    except FileNotFoundError:
        raise DatasetError(f"{path}: {what} not found") from None
    except UnsafeFileError as exc:
        raise DatasetError(str(exc)) from None
    except UnicodeDecodeError as exc:
        raise DatasetError(f"{path}: {what} is not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read {what} ({exc.strerror or exc})") from None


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


@dataclass
class Split:
    """The records of one category and split, with paths resolved against its folder."""

    root: Path
    category: str
    name: str
    records: list[Annotation]

    def __len__(self) -> int:
        return len(self.records)

    def __iter__(self) -> Iterator[Annotation]:
        return iter(self.records)

    def image_path(self, rec: Annotation) -> Path:
        return self.root / rec.image

    def mask_path(self, rec: Annotation) -> Path | None:
        return None if rec.mask is None else self.root / rec.mask

    def load_image(self, rec: Annotation):
        """The record's crop as an RGB ``PIL.Image`` of the record's ``width x height``.

        Raises:
            DatasetError: a missing, unreadable or truncated image, or one of another size than its
                record says (naming the file).
        """
        p = self.image_path(rec)
        img = open_image(p, root=self.root)
        if img.size != (rec.width, rec.height):
            raise DatasetError(
                f"{p}: image is {img.width}x{img.height} but record {rec.id!r} says "
                f"{rec.width}x{rec.height}; fix the record or the image"
            )
        return img

    def by_id(self) -> dict[str, Annotation]:
        return {r.id: r for r in self.records}


class Dataset:
    """A dataset folder in the nvsm format.

    Raises:
        DatasetError: the folder is not a dataset of this format version.
    """

    def __init__(self, root: str | Path):
        self.root = Path(root)
        meta_path = self.root / "dataset.json"
        if not meta_path.exists():
            raise DatasetError(
                f"{meta_path}: not found; is {self.root} an nvsm dataset (nvsm data synth/pascal3d/kitti)?"
            )
        try:
            self.meta = json.loads("\n".join(read_text_lines(meta_path, "dataset description", self.root)))
        except json.JSONDecodeError as exc:
            raise DatasetError(f"{meta_path}: not JSON ({exc}); rebuild or re-copy the dataset") from None
        if not isinstance(self.meta, dict):
            raise DatasetError(f"{meta_path}: not an nvsm dataset description (a JSON object is expected)")
        if self.meta.get("format") != FORMAT_NAME:
            raise DatasetError(f"{meta_path}: format is {self.meta.get('format')!r}, expected {FORMAT_NAME!r}")
        if self.meta.get("version") not in READ_VERSIONS:
            raise DatasetError(
                f"{meta_path}: format version {self.meta.get('version')} but this nvsm reads versions "
                f"{list(READ_VERSIONS)}; rebuild the dataset"
            )
        cats = self.meta.get("categories", {})
        if not isinstance(cats, dict) or not all(
            isinstance(v, dict) and isinstance(v.get("splits", {}), dict) for v in cats.values()
        ):
            raise DatasetError(f"{meta_path}: 'categories' must map each category to {{'splits': {{...}}}}")
        for cat, v in cats.items():
            check_name(cat, "category", str(meta_path))
            for sp in v.get("splits", {}):
                check_name(sp, "split", str(meta_path))
        try:
            check_dataset_meta(self.meta, str(meta_path))
        except SchemaError as exc:
            raise DatasetError(str(exc)) from None
        self._splits: dict[tuple[str, str], Split] = {}

    @property
    def categories(self) -> list[str]:
        return sorted(self.meta.get("categories", {}))

    def splits(self, category: str) -> list[str]:
        return sorted(self.meta["categories"].get(category, {}).get("splits", {}))

    def split(self, category: str, name: str, nonempty: bool = False) -> Split:
        """Load (and cache) the records of a category's split (``nonempty``: refuse one without records,
        as training does, naming its ``annotations.jsonl``)."""
        key = (category, name)
        if key in self._splits:
            split = self._splits[key]
            if nonempty and not split.records:
                raise DatasetError(f"{split.root / 'annotations.jsonl'}: no records; training needs images there")
            return split
        if category not in self.meta.get("categories", {}):
            raise DatasetError(f"{self.root}: no category {category!r}; it has {self.categories}")
        check_name(name, "split", str(self.root))
        folder = self.root / category / name
        ann = folder / "annotations.jsonl"
        if not ann.exists():
            raise DatasetError(f"{ann}: not found; splits of {category!r}: {self.splits(category)}")
        recs = []
        for i, line in enumerate(read_text_lines(ann, "annotations file", self.root), 1):
            if line.strip():
                where = f"{ann}:{i}"
                d = json_object_line(line, where, "a record", DatasetError)
                rec = Annotation.from_dict(d, where=where)
                check_relative(folder, rec.image, f"record {rec.id!r}: image", where)
                if rec.mask is not None:
                    check_relative(folder, rec.mask, f"record {rec.id!r}: mask", where)
                recs.append(rec)
        self._splits[key] = Split(folder, category, name, recs)
        return self.split(category, name, nonempty)


SPLITS_DIR = "fewshot"
"""Folder of a dataset that holds few-shot split files (not part of the content hash)."""


def write_conversion(
    out: Path,
    source: str,
    generator: dict[str, Any],
    items,
    convert: Callable[[DatasetWriter, Any], None],
    errors: ErrorPolicy,
    counts: Counter,
    *,
    nothing_kept: str,
    overwrite: bool,
    progress: bool,
    unit: str,
    root: Path | None = None,
) -> Path:
    """The converters' common loop: ``convert(writer, item)`` for every item into one atomic
    :class:`DatasetWriter`, bad items handled by ``errors``; stops with ``nothing_kept`` when
    ``counts["kept"]`` stays 0, and records ``counts`` in the generator metadata. With ``root`` (the
    source folder), ``convert`` reads only regular files inside it (:func:`nvsm.io.confined`)."""
    from tqdm import tqdm

    with (
        DatasetWriter(out, source=source, generator=generator, overwrite=overwrite, image_format="jpg") as writer,
        confined(root) if root is not None else contextlib.nullcontext(),
    ):
        for item in tqdm(items, desc=source, unit=unit, disable=not progress):
            try:
                convert(writer, item)
            except DatasetError as exc:
                errors.caught(exc)
        if counts["kept"] == 0:
            raise DatasetError(nothing_kept)
        counts["skipped_errors"] = len(errors.skipped)
        generator["counts"] = dict(sorted(counts.items()))
    log.info("%s: %s", source, ", ".join(f"{k} {v}" for k, v in sorted(counts.items())))
    return out


def hash_tree(root: Path) -> str:
    """SHA-256 over every file below ``root`` except ``dataset.json`` and few-shot split files."""
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root)
        if p.is_file() and p.name != "dataset.json" and rel.parts[0] != SPLITS_DIR:
            h.update(str(rel).encode())
            h.update(p.read_bytes())
    return h.hexdigest()


class DatasetWriter:
    """Write a dataset atomically.

    Usage::

        with DatasetWriter(out, source="synthetic", generator={...}) as w:
            w.add(record, image, mask=None, split="train")

    Records are written under ``<tmp>/<category>/<split>/`` and the temporary folder replaces ``out``
    only when the block finishes without an exception (an existing ``out`` is kept until then and
    replaced only with ``overwrite=True``).

    Raises:
        FileExistsError: ``out`` exists and ``overwrite`` is false.
    """

    def __init__(
        self,
        out: str | Path,
        source: str,
        generator: dict[str, Any] | None = None,
        overwrite: bool = False,
        image_format: str = "png",
    ):
        self.out = Path(out)
        self.restore_moved_aside(self.out)
        self.check_target(self.out, overwrite)
        if source not in SOURCES:
            raise ValueError(f"source: must be one of {SOURCES}, got {source!r}")
        self.source = source
        self.generator = generator or {}
        self.overwrite = overwrite
        self.image_format = image_format
        self.tmp = self.out.parent / f".{self.out.name}.tmp-{os.getpid()}"
        self._records: dict[tuple[str, str], list[Annotation]] = {}

    @staticmethod
    def restore_moved_aside(out: Path) -> None:
        """Put back the dataset a writer killed between its two renames had moved aside
        (``.NAME.old-PID`` of a process that no longer runs, with ``out`` missing)."""
        if out.exists():
            return
        for old in sorted(out.parent.glob(f".{out.name}.old-*")):
            pid = old.name.rsplit("-", 1)[-1]
            if pid.isdigit() and int(pid) != os.getpid() and not process_alive(int(pid)):
                old.rename(out)
                log.warning("%s: restored the dataset a killed writer had moved aside", out)
                return

    @staticmethod
    def check_target(out: str | Path, overwrite: bool = False) -> None:
        """Refuse ``out`` before any work when the writer would refuse it.

        Raises:
            DatasetError: ``out`` is a file.
            FileExistsError: ``out`` exists and ``overwrite`` is false.
        """
        out = Path(out)
        if out.exists() and not out.is_dir():
            raise DatasetError(f"{out}: is a file, not a dataset folder; choose another --out")
        if out.exists() and not overwrite:
            raise FileExistsError(f"{out}: exists; pass --overwrite to replace it")

    def __enter__(self) -> DatasetWriter:
        clean_temporaries(self.out.parent, (self.out.name,))  # what a killed writer left beside out
        if self.tmp.exists():
            shutil.rmtree(self.tmp)
        self.tmp.mkdir(parents=True)
        return self

    def add(self, rec: Annotation, image, split: str, mask=None) -> Annotation:
        """Write one image (a ``PIL.Image``), its optional mask (``PIL.Image`` mode ``L``) and record."""
        where = f"record {rec.id!r}"
        check_name(rec.id, "record id", where)
        check_name(rec.category, "category", where)
        check_name(split, "split", where)
        folder = self.tmp / rec.category / split
        (folder / "images").mkdir(parents=True, exist_ok=True)
        ext = self.image_format
        rec.image = f"images/{rec.id}.{ext}"
        kw = {"quality": 95} if ext in ("jpg", "jpeg") else {}
        image.save(folder / rec.image, **kw)
        if mask is not None:
            (folder / "masks").mkdir(exist_ok=True)
            rec.mask = f"masks/{rec.id}.png"
            mask.save(folder / rec.mask)
        rec.validate(f"record {rec.id}")
        self._records.setdefault((rec.category, split), []).append(rec)
        return rec

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            shutil.rmtree(self.tmp, ignore_errors=True)
            log.info("%s: dataset not written (%s)", self.out, type(exc).__name__)  # the error itself says why
            return
        cats: dict[str, Any] = {}
        for (cat, split), recs in sorted(self._records.items()):
            recs.sort(key=lambda r: r.id)
            ids = [r.id for r in recs]
            if len(set(ids)) != len(ids):
                shutil.rmtree(self.tmp, ignore_errors=True)
                raise DatasetError(f"{cat}/{split}: duplicate record ids")
            with (self.tmp / cat / split / "annotations.jsonl").open("w") as fh:
                for r in recs:
                    fh.write(r.to_json() + "\n")
            levels: dict[str, int] = {}
            for r in recs:
                levels[str(r.occlusion_level)] = levels.get(str(r.occlusion_level), 0) + 1
            cats.setdefault(cat, {"splits": {}})["splits"][split] = {
                "images": len(recs),
                "instances": len({r.instance for r in recs}),
                "occlusion_levels": levels,
                "labels": dict(sorted(Counter(r.label for r in recs).items())),
            }
        meta = {
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION,
            "source": self.source,
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "categories": cats,
            "generator": self.generator,
            "content_sha256": hash_tree(self.tmp),
        }
        (self.tmp / "dataset.json").write_text(json_text(meta, indent=2, sort_keys=True) + "\n")
        if self.out.exists():
            old = self.out.parent / f".{self.out.name}.old-{os.getpid()}"
            self.out.rename(old)
            self.tmp.rename(self.out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            self.out.parent.mkdir(parents=True, exist_ok=True)
            self.tmp.rename(self.out)
        log.info(
            "wrote dataset %s (%s)",
            self.out,
            ", ".join(f"{c}: {sum(s['images'] for s in v['splits'].values())} images" for c, v in cats.items()),
        )
