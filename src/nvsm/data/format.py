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

This module reads datasets (:class:`Dataset`, :class:`Split`, :func:`open_image`); the record and the
format's vocabulary are in :mod:`nvsm.data.records`, the writer in :mod:`nvsm.data.writer`, and every
name of the three is importable from here.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from nvsm.data.records import (
    CROP_SIZES,
    FORMAT_NAME,
    FORMAT_VERSION,
    LABELS,
    ON_ERROR,
    READ_VERSIONS,
    SOURCES,
    Annotation,
    DatasetError,
    ErrorPolicy,
    check_name,
    check_relative,
    crop_size,
)
from nvsm.data.writer import SPLITS_DIR, DatasetWriter, hash_tree, write_conversion
from nvsm.io import (
    MAX_IMAGE_PIXELS,
    UnsafeFileError,
    json_object_line,
    open_regular,
)
from nvsm.validate import SchemaError, check_dataset_meta

__all__ = [
    "CROP_SIZES",
    "crop_size",
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "READ_VERSIONS",
    "SOURCES",
    "LABELS",
    "DatasetError",
    "check_name",
    "check_relative",
    "ON_ERROR",
    "ErrorPolicy",
    "open_image",
    "open_photo",
    "read_text_lines",
    "Annotation",
    "Split",
    "Dataset",
    "SPLITS_DIR",
    "write_conversion",
    "hash_tree",
    "DatasetWriter",
]

log = logging.getLogger(__name__)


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
