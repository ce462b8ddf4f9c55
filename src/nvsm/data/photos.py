r"""Convert photographs listed in an index (JSON lines) into the nvsm dataset format: ``nvsm data photos``.

**Index.** One JSON object a line (blank lines ignored), e.g. ``real_car_photos/index.jsonl``:

==============  ==============================================================================
``file``        required: the photo's path relative to ``root`` (no absolute path, no ``..``)
``bbox``        optional ``[x0, y0, x1, y1]`` object box in the photo's pixels (continuous
                coordinates, :mod:`nvsm.geometry`: the photo spans ``[0, W] x [0, H]``);
                ``null`` or absent: the whole photo
``viewpoint``   optional coarse viewpoint (:data:`nvsm.metrics.VIEWPOINTS`: ``front``,
                ``front_left``, ``left``, ``rear_left``, ``rear``, ``rear_right``, ``right``,
                ``front_right``; PASCAL3D+'s 45-degree azimuth bins); ``null``: none
``azimuth_deg``, ``elevation_deg``, ``theta_deg``
                optional full pose in degrees (all three or none), PASCAL3D+'s convention
                relative to the ray through the box centre; not together with ``viewpoint``
``dataset``     optional name of the photo's source (default ``"photos"``); ``--datasets``
                selects by it and ``--split-by dataset`` splits by it
``width``, ``height``  optional: the photo's size as viewers show it; checked against the decoded file
``id``          optional record id (default: the file's stem); unique per split
==============  ==============================================================================

Other fields (``source_repo``, ``sha256``, ...) are kept in the record's ``extra["index"]``.

**Upright.** Photos are read as viewers show them (:func:`nvsm.data.format.open_photo`, as ``nvsm
predict`` reads them): a file stored sideways with an EXIF ``Orientation`` tag (phone photos) is turned
upright first, so ``bbox``, ``width`` and ``height`` refer to the upright photo.

**Label kinds** (the format's ``label``, :mod:`nvsm.data.format`): a pose gives ``"pose"``, a
viewpoint ``"viewpoint"``, neither ``"none"``.

**Splits** (``split_by``): ``"label"`` (default): unlabelled photos go to ``train`` (an unlabelled
pool), photos with a viewpoint or a pose to ``test`` (for measuring), so labels never sit in the
pool and the pool is never scored; ``"dataset"``: one split per index ``dataset`` value;
``split_name="NAME"`` puts every selected photo into split ``NAME`` (a warning names the label
counts when they mix kinds).

**Crop** (the converters' NeMo normalisation, :func:`nvsm.geometry.normalise_crop`, one
implementation): the crop is centred on the box centre (the principal point of the record, the
crop centre) and scaled so that the object looks as if it were at distance 5 seen with focal
``3000 * scale``. A photo has no distance, so the scale comes from the box (``fit``):

``fill`` is the share of the box's width and height that the object spans (1: a tight box; less for
boxes with a margin, e.g. whole photos with background around the object): the object's own box
is ``fill`` times the given one, and it is that box that is matched:

* ``"object"`` (default): the object's box is matched to the category's reference box, the largest
  width ``W_ref`` and height ``H_ref`` over azimuths that the category's cuboid
  (:data:`nvsm.mesh.CATEGORY_DIMENSIONS`) projects to at distance 5, elevation
  ``reference_elevation_deg`` (0) and focal ``3000 * scale``: ``r = min(W_ref / w_box,
  H_ref / h_box) / fill``. A tight box of a car seen from the side is then limited by its width, seen from
  the front by its height. Calibration (:func:`fit_ratios`, on the 600 rendered car training
  images of ``nvsm data synth``'s default ``data/synth``, their true boxes): the fitted scale over the
  true one has median 0.97 (10th-90th percentile 0.83-1.08) with elevation 0, and 1.15 (1.07-1.42)
  with elevation 10 (the cuboid's box is taller than a car's), hence 0.
* ``"crop"``: the object's box is fitted into the crop keeping its aspect, ``r = min(W / w_box,
  H / h_box) / fill``.

The scale is recorded in ``extra`` (``crop_scale``) with the estimated distance ``distance_est = 5 /
(r / normalisation(5))`` of the object at the stated default focal (below).

**Aspect.** Photos are cropped with square pixels, as they are. Some sources squash their photos
(the web photos of ``real_car_photos`` were all resized to 256 x 256, aspect not kept, from unknown
originals): ``aspect`` stretches every selected photo horizontally by this factor before cropping
(``> 1`` widens; 1, the default, keeps the pixels as they are since the true factor is unknown), and
``aspect_for`` sets it per index ``dataset``. The factor is recorded per record.

**Focal.** Photos carry no focal length. Each record's ``extra["source_focal"]`` holds the default
``default_focal(W, H) = max(W, H) / (2 tan(DEFAULT_FOV_DEG / 2))`` (a 55-degree field of view over the
larger side); it does not change the crop (the scale depends on the box only) and serves to relate a
pose to the photo's camera (the ray through the box centre).

**Boxes outside the photo** are clipped to the photo (``extra["box_clipped"] = true``, counted);
a box that is empty after clipping, or not 4 finite numbers with ``x1 > x0`` and ``y1 > y0``, is an
error. Bad index lines (not JSON, missing ``file``, a bad field, an unknown viewpoint, a duplicate
file, a photo that cannot be read or whose size differs from ``width``/``height``) raise
:class:`~nvsm.data.format.DatasetError` naming ``index.jsonl:LINE`` with ``on_error="stop"``, or are
logged and skipped with ``on_error="skip"``. The output is written atomically.

The index is parsed by :mod:`nvsm.data.photo_index` (its names are importable from here too).
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from nvsm.data.format import (
    Annotation,
    DatasetError,
    DatasetWriter,
    ErrorPolicy,
    crop_size,
    open_photo,
    write_conversion,
)
from nvsm.data.photo_index import INDEX_FIELDS, POSE_KEYS, PhotoEntry, parse_index_line, read_index
from nvsm.geometry import (
    CANONICAL_DISTANCE,
    CANONICAL_FOCAL,
    Camera,
    make_poses,
    normalisation_scale,
    normalise_crop,
    project_points,
)
from nvsm.mesh import CATEGORY_DIMENSIONS

__all__ = [
    "DEFAULT_FOV_DEG",
    "REFERENCE_ELEVATION_DEG",
    "FITS",
    "SPLIT_BY",
    "INDEX_FIELDS",
    "POSE_KEYS",
    "default_focal",
    "reference_box",
    "PhotoEntry",
    "parse_index_line",
    "read_index",
    "clip_box",
    "crop_scale_for_box",
    "PhotoCrop",
    "photo_crop",
    "convert_photos",
    "fit_ratios",
    "parse_aspect_for",
]

log = logging.getLogger(__name__)

DEFAULT_FOV_DEG = 55.0
"""Field of view (degrees, over the photo's larger side) assumed when a photo has no focal length."""

REFERENCE_ELEVATION_DEG = 0.0
"""Camera elevation of the reference box (calibrated on rendered cars: see the module docstring)."""

FITS = ("object", "crop")
SPLIT_BY = ("label", "dataset")


def default_focal(width: float, height: float, fov_deg: float = DEFAULT_FOV_DEG) -> float:
    """Focal length (pixels) of a ``width x height`` photo with ``fov_deg`` over its larger side."""
    if not 0 < fov_deg < 180:
        raise ValueError(f"fov_deg: must lie in (0, 180), got {fov_deg}")
    return max(width, height) / (2.0 * math.tan(math.radians(fov_deg) / 2.0))


def reference_box(
    category: str,
    scale: float = 1.0,
    elevation_deg: float = REFERENCE_ELEVATION_DEG,
    ranges: Sequence[Sequence[float]] | None = None,
) -> tuple[float, float]:
    """``(W_ref, H_ref)``: the largest box width and height (crop pixels) of the category's cuboid at
    distance 5, focal ``3000 * scale``, elevation ``elevation_deg``, over azimuths every 5 degrees.

    Raises:
        ValueError: no default cuboid or crop size for ``category`` (and no ``ranges``).
    """
    if ranges is None:
        if category not in CATEGORY_DIMENSIONS:
            raise ValueError(
                f"category: no default cuboid for {category!r} (known: {sorted(CATEGORY_DIMENSIONS)}); pass ranges"
            )
        ranges = CATEGORY_DIMENSIONS[category]
    (x0, x1), (y0, y1), (z0, z1) = ranges
    corners = torch.tensor([[x, y, z] for x in (x0, x1) for y in (y0, y1) for z in (z0, z1)], dtype=torch.float64)
    az = torch.arange(72, dtype=torch.float64) * math.radians(5.0)
    poses = make_poses(az, math.radians(elevation_deg), 0.0, CANONICAL_DISTANCE, dtype=torch.float64)
    h, w = crop_size(category, scale)
    cam = Camera(CANONICAL_FOCAL * scale, (h, w), torch.tensor([w / 2.0, h / 2.0], dtype=torch.float64))
    uv, _ = project_points(corners, poses, cam)  # (72, 8, 2)
    ext = uv.amax(1) - uv.amin(1)
    return float(ext[:, 0].max()), float(ext[:, 1].max())


def clip_box(
    box: tuple[float, float, float, float], width: float, height: float
) -> tuple[tuple[float, float, float, float], bool]:
    """The box clipped to ``[0, width] x [0, height]`` and whether clipping changed it.

    Raises:
        ValueError: nothing of the box lies inside the photo.
    """
    x0, y0, x1, y1 = max(0.0, box[0]), max(0.0, box[1]), min(float(width), box[2]), min(float(height), box[3])
    if not (x1 > x0 and y1 > y0):
        raise ValueError(f"box {list(box)} lies outside the {width}x{height} photo")
    out = (x0, y0, x1, y1)
    return out, out != tuple(box)


def crop_scale_for_box(
    box_size: tuple[float, float],
    category: str,
    scale: float = 1.0,
    fit: str = "object",
    fill: float = 1.0,
    reference: tuple[float, float] | None = None,
) -> float:
    """The resize factor ``r`` (crop pixels per photo pixel) for a box of ``(w, h)`` photo pixels
    (see the module docstring, ``fit``).

    Raises:
        ValueError: unknown ``fit``, a non-positive ``fill`` or box side.
    """
    if fit not in FITS:
        raise ValueError(f"fit: must be one of {FITS}, got {fit!r}")
    if not fill > 0:
        raise ValueError(f"fill: must be positive, got {fill}")
    bw, bh = box_size
    if not (bw > 0 and bh > 0):
        raise ValueError(f"box size must be positive, got {box_size}")
    if fit == "object":
        wr, hr = reference if reference is not None else reference_box(category, scale)
    else:
        hr, wr = crop_size(category, scale)
    return min(wr / bw, hr / bh) / fill


@dataclass
class PhotoCrop:
    """A photo normalised around its box: ``crop`` (``PIL.Image``), the :class:`nvsm.geometry.CropInfo`
    in the (stretched) photo's pixels, the box used (clipped, stretched), whether it was clipped, the
    horizontal stretch and the estimated distance (object units at ``source_focal``)."""

    crop: Any
    info: Any
    box: tuple[float, float, float, float]
    clipped: bool
    aspect: float
    source_focal: float
    distance_est: float


def photo_crop(
    image,
    box: Sequence[float] | None,
    category: str,
    scale: float = 1.0,
    *,
    fit: str = "object",
    fill: float = 1.0,
    aspect: float = 1.0,
    focal: float | None = None,
    reference: tuple[float, float] | None = None,
) -> PhotoCrop:
    """Normalise a photo around an object box, as the converters do (:func:`nvsm.geometry.normalise_crop`):
    centred on the box centre, scaled by :func:`crop_scale_for_box`, size
    :func:`nvsm.data.format.crop_size` ``(category, scale)``.

    Args:
        image: the photo, a ``PIL.Image`` (RGB).
        box: ``[x0, y0, x1, y1]`` photo pixels (clipped to the photo), or ``None`` for the whole photo.
        aspect: stretch the photo horizontally by this factor first (undoes a source's squash).
        focal: the photo's focal in pixels (default :func:`default_focal` of the, possibly stretched,
            photo); it does not change the crop, only ``distance_est``.

    Raises:
        ValueError: a box outside the photo, bad ``fit``, ``fill`` or ``aspect``.
    """
    from PIL import Image

    if not (aspect > 0 and math.isfinite(aspect)):
        raise ValueError(f"aspect: must be a positive number, got {aspect}")
    w0, h0 = image.size
    if box is None:
        b, clipped = (0.0, 0.0, float(w0), float(h0)), False
    else:
        b, clipped = clip_box(tuple(float(v) for v in box), w0, h0)  # type: ignore[arg-type]
    if aspect != 1.0:
        w1 = max(1, int(round(w0 * aspect)))
        sx = w1 / w0
        image = image.resize((w1, h0), Image.Resampling.BICUBIC)
        b = (b[0] * sx, b[1], b[2] * sx, b[3])
    out_size = crop_size(category, scale)
    r = crop_scale_for_box((b[2] - b[0], b[3] - b[1]), category, scale, fit, fill, reference)
    f_src = focal if focal is not None else default_focal(*image.size)
    # normalise_crop scales by normalisation_scale(d, f) * scale; choose d so that this is r
    d_est = r / (scale * normalisation_scale(1.0, f_src))
    centre = ((b[0] + b[2]) / 2.0, (b[1] + b[3]) / 2.0)
    crop, info = normalise_crop(image, centre, d_est, f_src, out_size, b, out_scale=scale)
    return PhotoCrop(crop, info, b, clipped, aspect, f_src, d_est)


def convert_photos(
    index: str | Path,
    root: str | Path,
    out: str | Path,
    category: str = "car",
    scale: float = 0.5,
    *,
    fit: str = "object",
    fill: float = 1.0,
    aspect: float = 1.0,
    aspect_for: dict[str, float] | None = None,
    datasets: Sequence[str] | None = None,
    split_by: str = "label",
    split_name: str | None = None,
    reference_elevation_deg: float = REFERENCE_ELEVATION_DEG,
    on_error: str = "stop",
    overwrite: bool = False,
    progress: bool = True,
) -> Path:
    """Convert the photos of an index into an nvsm dataset of normalised crops (see the module docstring).

    Args:
        index: the index file (JSON lines).
        root: the folder the index's ``file`` paths are relative to.
        out: the dataset folder to write.
        category: the objects' category (sets the crop size and the reference cuboid).
        scale: crop scale; 0.5 (``nvsm data synth``'s default) gives the 128 x 336 car crop of the
            rendered benchmark's models, 1 NeMo's 256 x 672. It must match the models that use it.
        fit, fill: how the box sets the crop's scale (module docstring).
        aspect: horizontal stretch of every photo; ``aspect_for`` overrides it per index ``dataset``.
        datasets: keep only photos whose index ``dataset`` is one of these.
        split_by: ``"label"`` or ``"dataset"`` (ignored with ``split_name``).
        split_name: put every photo into this one split.
        on_error: ``"stop"`` (raise) or ``"skip"`` (warn naming the file and line, continue).

    Returns:
        The dataset folder.

    Raises:
        DatasetError: bad input with ``on_error="stop"``, a missing index, or no photo kept.
        FileExistsError: ``out`` exists and ``overwrite`` is false.
        ValueError: bad arguments.
    """
    index, root, out = Path(index), Path(root), Path(out)
    errors = ErrorPolicy(on_error)
    aspect_for = _check_options(split_by, split_name, scale, aspect, aspect_for)
    out_size = crop_size(category, scale)
    reference = reference_box(category, scale, reference_elevation_deg) if fit == "object" else None
    crop_scale_for_box((1.0, 1.0), category, scale, fit, fill, reference)  # validates fit and fill early
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out}: exists; pass --overwrite to replace it")
    if not root.is_dir():
        raise DatasetError(f"{root}: photo root folder not found")
    entries = read_index(index, errors)
    counts: Counter[str] = Counter()
    counts["index_lines"] = len(entries)
    entries = _select_entries(entries, datasets, aspect_for, index)
    job = _PhotoConversion(
        index, root, category, scale, fit, fill, aspect, aspect_for, reference, out_size, split_by, split_name
    )
    kinds = job.label_kinds(entries)
    return write_conversion(
        out,
        "photos",
        job.generator(kinds, datasets, reference_elevation_deg, on_error),
        entries,
        lambda writer, e: job.convert(writer, e, counts),
        errors,
        counts,
        nothing_kept=f"{index}: no photo converted; nothing written to {out}",
        overwrite=overwrite,
        progress=progress,
        unit="photo",
        root=root,
    )


def _check_options(
    split_by: str, split_name: str | None, scale: float, aspect: float, aspect_for: dict[str, float] | None
) -> dict[str, float]:
    """Refuse :func:`convert_photos`'s bad split, scale and aspect options; return ``aspect_for`` as a dict.

    Raises:
        ValueError: naming the option.
    """
    if split_by not in SPLIT_BY:
        raise ValueError(f"split_by: must be one of {SPLIT_BY}, got {split_by!r}")
    if split_name is not None and (not split_name or "/" in split_name or split_name.startswith(".")):
        raise ValueError(f"split_name: a folder name, got {split_name!r}")
    if not scale > 0:
        raise ValueError(f"scale: must be positive, got {scale}")
    aspect_for = dict(aspect_for or {})
    for k, v in [("*", aspect), *aspect_for.items()]:
        if not (v > 0 and math.isfinite(v)):
            raise ValueError(f"aspect ({k}): must be a positive number, got {v}")
    return aspect_for


def _select_entries(
    entries: list[PhotoEntry], datasets: Sequence[str] | None, aspect_for: dict[str, float], index: Path
) -> list[PhotoEntry]:
    r"""The entries of the index ``dataset``\ s asked for (all with ``datasets=None``).

    Raises:
        ValueError: a dataset asked for (or given an aspect) that no selected entry has.
    """
    if datasets is not None:
        known = {e.dataset for e in entries}
        unknown = sorted(set(datasets) - known)
        if unknown:
            raise ValueError(f"datasets: {unknown} not in {index} (it has {sorted(known)})")
        entries = [e for e in entries if e.dataset in set(datasets)]
    unknown_aspect = sorted(set(aspect_for) - {e.dataset for e in entries})
    if unknown_aspect:
        raise ValueError(f"aspect_for: no selected photo has dataset {unknown_aspect}")
    return entries


@dataclass(frozen=True)
class _PhotoConversion:
    """The settings every photo of one :func:`convert_photos` run is converted with."""

    index: Path
    root: Path
    category: str
    scale: float
    fit: str
    fill: float
    aspect: float
    aspect_for: dict[str, float]
    reference: tuple[float, float] | None
    out_size: tuple[int, int]
    split_by: str
    split_name: str | None

    def split_of(self, e: PhotoEntry) -> str:
        if self.split_name is not None:
            return self.split_name
        if self.split_by == "dataset":
            return e.dataset
        return "train" if e.label == "none" else "test"

    def label_kinds(self, entries: Sequence[PhotoEntry]) -> dict[str, Counter[str]]:
        """The label kinds of ``entries`` per split (a split mixing kinds is logged as a warning)."""
        kinds: dict[str, Counter[str]] = {}
        for e in entries:
            kinds.setdefault(self.split_of(e), Counter())[e.label] += 1
        for s, c in sorted(kinds.items()):
            if len(c) > 1:
                log.warning("split %r mixes label kinds: %s", s, dict(sorted(c.items())))
        return kinds

    def generator(
        self,
        kinds: dict[str, Counter[str]],
        datasets: Sequence[str] | None,
        reference_elevation_deg: float,
        on_error: str,
    ) -> dict[str, Any]:
        """The dataset card's ``generator`` entry (``kinds``: label kinds per split)."""
        reference = self.reference
        return {
            "converter": "nvsm.data.photos.convert_photos",
            "index": str(self.index),
            "root": str(self.root),
            "category": self.category,
            "scale": self.scale,
            "crop": list(self.out_size),
            "fit": self.fit,
            "fill": self.fill,
            "reference_box": list(reference) if reference else None,
            "reference_elevation_deg": reference_elevation_deg,
            "aspect": self.aspect,
            "aspect_for": self.aspect_for,
            "datasets": list(datasets) if datasets is not None else None,
            "split_by": self.split_by if self.split_name is None else None,
            "split_name": self.split_name,
            "default_fov_deg": DEFAULT_FOV_DEG,
            "labels_per_split": {s: dict(sorted(c.items())) for s, c in sorted(kinds.items())},
            "on_error": on_error,
        }

    def convert(self, writer: DatasetWriter, e: PhotoEntry, counts: Counter[str]) -> None:
        """Crop the photo of entry ``e``, write its record, and count it in ``counts``.

        Raises:
            DatasetError: an unreadable photo, a size other than the index says, or a bad box
                (naming the index line).
        """
        where = f"{self.index}:{e.line}"
        image = open_photo(self.root / e.file)  # upright, as nvsm predict reads photos
        if (e.width is not None and e.width != image.width) or (e.height is not None and e.height != image.height):
            raise DatasetError(
                f"{where}: {e.file} is {image.width}x{image.height}, the index says {e.width}x{e.height}"
            )
        a = self.aspect_for.get(e.dataset, self.aspect)
        try:
            pc = photo_crop(
                image,
                e.bbox,
                self.category,
                self.scale,
                fit=self.fit,
                fill=self.fill,
                aspect=a,
                reference=self.reference,
            )
        except ValueError as exc:
            raise DatasetError(f"{where}: {exc}") from None
        writer.add(self.record(e, image, pc, a), pc.crop, split=self.split_of(e))
        counts["kept"] += 1
        counts[f"label_{e.label}"] += 1
        counts["box_clipped"] += int(pc.clipped)

    def record(self, e: PhotoEntry, image, pc: PhotoCrop, a: float) -> Annotation:
        """The record of entry ``e``'s crop ``pc`` of ``image`` (stretched by aspect ``a``)."""
        h, w = self.out_size
        az, el, th = e.pose if e.pose is not None else (None, None, None)
        return Annotation(
            id=e.id,
            image="",
            category=self.category,
            azimuth=az,
            elevation=el,
            theta=th,
            distance=CANONICAL_DISTANCE,
            focal=CANONICAL_FOCAL * self.scale,
            principal=[w / 2.0, h / 2.0],
            bbox=[float(v) for v in pc.info.bbox],
            height=h,
            width=w,
            instance=e.id,
            source="photos",
            label=e.label,
            viewpoint=e.viewpoint,
            extra={
                "file": e.file,
                "index_line": e.line,
                "dataset": e.dataset,
                "source_size": [image.width, image.height],
                "source_bbox": list(e.bbox) if e.bbox is not None else None,
                "box_clipped": pc.clipped,
                "aspect": a,
                "crop_scale": pc.info.scale,
                "source_focal": pc.source_focal,
                "distance_est": pc.distance_est,
                "index": e.rest,
            },
        )


def fit_ratios(records: Sequence[Annotation], reference: tuple[float, float]) -> list[float]:
    """How well ``fit="object"`` sizes objects whose true scale is known: for each record with a pose
    (a normalised crop, e.g. a render), the scale :func:`crop_scale_for_box` gives its box (crop
    pixels) with ``reference`` over the scale that puts it at distance 5, ``distance / 5``. 1 is
    exact; above 1 the fit makes the object too large.

    Raises:
        ValueError: a record without a pose or with an empty box.
    """
    out = []
    for r in records:
        if not r.has_pose:
            raise ValueError(f"record {r.id}: fit_ratios needs records with a pose (label {r.label!r})")
        w, h = r.bbox[2] - r.bbox[0], r.bbox[3] - r.bbox[1]
        out.append(
            crop_scale_for_box((w, h), r.category, fit="object", reference=reference)
            / (r.distance / CANONICAL_DISTANCE)
        )
    return out


def parse_aspect_for(items: Sequence[str]) -> dict[str, float]:
    """``["web=1.33", ...]`` -> ``{"web": 1.33}`` (the CLI's ``--aspect-for``).

    Raises:
        ValueError: an item that is not ``NAME=NUMBER``.
    """
    out = {}
    for it in items:
        name, sep, val = it.partition("=")
        try:
            out[name] = float(val)
        except ValueError:
            sep = ""
        if not sep or not name:
            raise ValueError(f"--aspect-for: expected DATASET=FACTOR, got {it!r}")
    return out
