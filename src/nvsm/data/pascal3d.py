r"""Convert PASCAL3D+ (release 1.1) into the nvsm dataset format (:mod:`nvsm.data.format`).

Input layout (the official release, ImageNet part)::

    <root>/Images/<cat>_imagenet/<name>.JPEG
    <root>/Annotations/<cat>_imagenet/<name>.mat     MATLAB struct ``record`` (read with scipy.io.loadmat)
    <root>/Image_sets/<cat>_imagenet_train.txt       -> our split ``train``
    <root>/Image_sets/<cat>_imagenet_val.txt         -> our split ``test``
    <root>/CAD/<cat>/NN.off                          CAD models (OFF meshes), NN = 01, 02, ...

Fields read from ``record``: ``imgsize`` (``[width, height, depth]``) and, for **every** object
``objects(k)`` whose ``class`` is the category, ``bbox``, ``cad_index``, ``truncated``,
``occluded``, ``difficult`` and ``viewpoint.{azimuth, elevation, theta, distance, focal, px, py,
viewport}`` (angles in degrees). Each kept object becomes one record with id ``<name>_<k>``,
``k`` the 0-based index of the object in ``record.objects`` (all objects, any class).

Conventions (see :mod:`nvsm.geometry` for the pose and pixel conventions):

* PASCAL3D+'s camera model is exactly :func:`nvsm.geometry.project_points` with focal
  ``focal * viewport`` pixels; angles are converted to radians, azimuth wrapped to ``[0, 2*pi)``,
  theta to ``(-pi, pi]``.
* **Pixels.** PASCAL3D+ uses MATLAB image coordinates: 1-based, pixel centres at integers. nvsm's
  continuous coordinates have pixel ``(row, col)`` (0-based) covering ``[col, col + 1)``, so a point
  ``x_matlab`` is ``u = x_matlab - 0.5`` (used for the principal point ``(px, py)``), and a box of
  inclusive 1-based pixel indices ``[x1, y1, x2, y2]`` spans ``[x1 - 1, y1 - 1, x2, y2]``.
* The crop is NeMo's (:func:`nvsm.geometry.normalise_crop`): the image is rescaled so that the
  object looks as if it were at distance 5 seen with focal ``3000 * scale``, centred on the
  principal point, size :func:`nvsm.data.format.crop_size`. Records then hold distance 5, focal
  ``3000 * scale``, principal ``[W/2, H/2]`` and the object box mapped into the crop (not clipped).
  The rescaling is exact for points in the plane through the object origin parallel to the image
  plane (and for every point when the annotated distance is 5); other points carry NeMo's
  perspective approximation (relative error ~ ``z * |1/d - 1/5|`` for depth offset ``z``).

Filters: objects of other classes are ignored; objects with an empty viewpoint (not annotated) or a
distance ``<= 0`` (only a coarse viewpoint; NeMo's ``224 / min(bbox)`` fallback gives no usable
distance) are skipped and counted; ``truncated``, ``occluded`` and ``difficult`` objects are
dropped unless the matching ``keep_*`` flag is set.

Bad input (a missing or unreadable image, a missing or malformed ``.mat``, an unknown category, a
missing list or CAD folder) raises :class:`~nvsm.data.format.DatasetError` naming the file with
``on_error="stop"``, or is logged as a warning naming the file and skipped with ``on_error="skip"``.
The output is written atomically (:class:`~nvsm.data.format.DatasetWriter`).

The category's cuboid, the per-axis 99%-coverage box of all its CAD vertices
(:func:`nvsm.mesh.cuboid_dimensions_from_points`), is stored in the dataset's generator metadata
under ``cuboid_ranges``.

The release's files (OFF meshes, ``.mat`` records) are read by :mod:`nvsm.data.pascal3d_release`;
its names are importable from here too.
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from nvsm.data.format import (
    CROP_SIZES,
    Annotation,
    DatasetError,
    DatasetWriter,
    ErrorPolicy,
    check_name,
    crop_size,
    open_image,
    read_text_lines,
    write_conversion,
)
from nvsm.data.pascal3d_release import (
    VIEWPOINT_FIELDS,
    PascalObject,
    PascalRecord,
    category_cuboid_ranges,
    load_off,
    parse_record,
    read_annotation,
)
from nvsm.geometry import CANONICAL_DISTANCE, CANONICAL_FOCAL, normalise_crop

__all__ = [
    "SPLIT_LISTS",
    "IMAGE_EXTENSIONS",
    "VIEWPOINT_FIELDS",
    "load_off",
    "category_cuboid_ranges",
    "PascalObject",
    "PascalRecord",
    "parse_record",
    "read_annotation",
    "convert_pascal3d",
]

log = logging.getLogger(__name__)

SPLIT_LISTS: dict[str, str] = {"train": "train", "test": "val"}
"""Our split name -> the suffix of PASCAL3D+'s ``Image_sets/<cat>_imagenet_<suffix>.txt``."""

IMAGE_EXTENSIONS = (".JPEG", ".jpg", ".jpeg", ".JPG", ".png", ".PNG")
"""Image file extensions tried, in this order."""

# --------------------------------------------------------------------------------------------
# Conversion
# --------------------------------------------------------------------------------------------


def _find_image(folder: Path, name: str) -> Path:
    for ext in IMAGE_EXTENSIONS:
        p = folder / f"{name}{ext}"
        if p.is_file():
            return p
    raise DatasetError(f"{folder / (name + IMAGE_EXTENSIONS[0])}: image not found")


def _read_list(path: Path, errors: ErrorPolicy) -> list[str]:
    """The image names of an ``Image_sets`` list. An entry that is not a plain file name (``/``,
    ``..``: it would make the converter read, and name its output, outside the release) is refused
    by ``errors`` (naming the list and line)."""
    names = []
    for i, line in enumerate(read_text_lines(path, "image list", path.parent.parent), 1):
        s = line.strip()
        if s:
            name = s.split()[0]
            try:
                names.append(check_name(name, "image-set entry", f"{path}:{i}"))
            except DatasetError as exc:
                errors.caught(exc)
    return names


def _object_record(
    cat: str, name: str, obj: PascalObject, scale: float, out_size: tuple[int, int], image
) -> tuple[Annotation, Any]:
    """Crop one object and build its record (the viewpoint is known to be complete and valid)."""
    vp = obj.viewpoint
    assert vp is not None
    focal_px = vp["focal"] * vp["viewport"]
    principal = (vp["px"] - 0.5, vp["py"] - 0.5)  # MATLAB pixel centres -> continuous coordinates
    assert obj.bbox is not None
    x1, y1, x2, y2 = obj.bbox
    bbox_src = (x1 - 1.0, y1 - 1.0, x2, y2)  # inclusive 1-based pixel indices -> continuous box
    crop, info = normalise_crop(image, principal, vp["distance"], focal_px, out_size, bbox_src, out_scale=scale)
    h, w = out_size
    theta = math.radians(vp["theta"])
    rec = Annotation(
        id=f"{name}_{obj.index}",
        image="",
        category=cat,
        azimuth=math.radians(vp["azimuth"]) % (2 * math.pi),
        elevation=math.radians(vp["elevation"]),
        theta=math.atan2(math.sin(theta), math.cos(theta)),
        distance=CANONICAL_DISTANCE,
        focal=CANONICAL_FOCAL * scale,
        principal=[w / 2.0, h / 2.0],
        bbox=[float(v) for v in info.bbox],  # type: ignore[union-attr]
        height=h,
        width=w,
        instance=f"cad{obj.cad_index:02d}",
        source="pascal3d",
        occlusion_level=0,
        extra={
            "image_name": name,
            "object_index": obj.index,
            "truncated": obj.truncated,
            "occluded": obj.occluded,
            "difficult": obj.difficult,
            "cad_index": obj.cad_index,
            "source_principal": list(principal),
            "source_bbox": list(bbox_src),
            "source_distance": vp["distance"],
            "source_focal": focal_px,
            "crop_scale": info.scale,
        },
    )
    return rec, crop


def _check_viewpoint(path: Path, obj: PascalObject) -> str | None:
    """``None`` if usable, else why the object is malformed (an error, not a filter)."""
    vp = obj.viewpoint
    assert vp is not None
    bad = [f for f in VIEWPOINT_FIELDS if vp[f] is None or not math.isfinite(vp[f])]
    if bad:
        return f"{path}: record.objects({obj.index + 1}).viewpoint lacks, or has empty or non-finite, {bad}"
    if not vp["focal"] * vp["viewport"] > 0:
        return f"{path}: record.objects({obj.index + 1}).viewpoint focal*viewport must be positive"
    if obj.bbox is None:
        return f"{path}: record.objects({obj.index + 1}) has no bbox"
    if obj.cad_index is None or obj.cad_index < 1:
        return f"{path}: record.objects({obj.index + 1}) has no valid cad_index"
    return None


def _check_request(root: Path, out: Path, subset: str, scale: float, on_error: str, overwrite: bool) -> ErrorPolicy:
    """Refuse a conversion before any work (a bad argument, no release at ``root``, an existing
    ``out``); return the error policy of ``on_error``.

    Raises:
        ValueError: a subset other than ``imagenet``, a non-positive scale, an unknown ``on_error``.
        DatasetError: ``root`` has no ``Annotations`` folder.
        FileExistsError: ``out`` exists and ``overwrite`` is false.
    """
    if subset != "imagenet":
        raise ValueError(f"subset: only 'imagenet' is supported (NeMo's choice), got {subset!r}")
    if not scale > 0:
        raise ValueError(f"scale: must be positive, got {scale}")
    errors = ErrorPolicy(on_error)
    if not (root / "Annotations").is_dir():
        raise DatasetError(f"{root / 'Annotations'}: not found; is {root} a PASCAL3D+ release?")
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out}: exists; pass --overwrite to replace it")
    return errors


def _plan_jobs(
    root: Path, subset: str, categories: Sequence[str], errors: ErrorPolicy
) -> tuple[list[tuple[str, str, str]], dict[str, list[list[float]]], dict[str, dict[str, str]]]:
    """What to convert: ``(category, split, image name)`` for every image of each category's train
    and test lists, the categories' cuboid ranges (from their CAD models), and the lists read
    (relative to ``root``). A category or list that cannot be read is handled by ``errors``."""
    jobs: list[tuple[str, str, str]] = []  # (category, split, image name)
    cuboids: dict[str, list[list[float]]] = {}
    lists: dict[str, dict[str, str]] = {}
    for cat in categories:
        ann_dir = root / "Annotations" / f"{cat}_{subset}"
        if cat not in CROP_SIZES:
            errors(f"{ann_dir}: unknown category {cat!r}; known: {sorted(CROP_SIZES)}")
            continue
        if not ann_dir.is_dir():
            errors(f"{ann_dir}: annotation folder of category {cat!r} not found")
            continue
        try:
            cuboids[cat] = [list(r) for r in category_cuboid_ranges(root / "CAD" / cat)]
        except DatasetError as exc:
            errors.caught(exc)
            continue
        split_names: dict[str, list[str]] = {}
        for split, suffix in SPLIT_LISTS.items():
            list_path = root / "Image_sets" / f"{cat}_{subset}_{suffix}.txt"
            try:
                names = _read_list(list_path, errors)
            except DatasetError as exc:
                errors.caught(exc)
                continue
            lists.setdefault(cat, {})[split] = str(list_path.relative_to(root))
            split_names[split] = list(dict.fromkeys(names))
            jobs.extend((cat, split, n) for n in split_names[split])
        both = set(split_names.get("train", ())) & set(split_names.get("test", ()))
        if both:
            log.warning("%s: %d images are listed for both train and test (e.g. %s)", cat, len(both), min(both))
    return jobs, cuboids, lists


def convert_pascal3d(
    root: str | Path,
    out: str | Path,
    categories: Sequence[str] | None = None,
    scale: float = 1.0,
    subset: str = "imagenet",
    on_error: str = "stop",
    keep_truncated: bool = False,
    keep_occluded: bool = False,
    keep_difficult: bool = False,
    overwrite: bool = False,
    progress: bool = True,
) -> Path:
    """Convert a PASCAL3D+ release into an nvsm dataset (see the module docstring).

    Args:
        root: the release folder (holding ``Images``, ``Annotations``, ``Image_sets``, ``CAD``).
        out: the dataset folder to write.
        categories: the categories to convert; ``None``: every ``Annotations/<cat>_imagenet``
            folder found.
        scale: crop scale (1: NeMo's crop sizes and focal 3000; 0.25 for quick CPU work).
        subset: the PASCAL3D+ part; only ``"imagenet"`` is supported.
        on_error: ``"stop"`` (raise) or ``"skip"`` (warn naming the file, continue).
        keep_truncated, keep_occluded, keep_difficult: keep objects flagged so.
        overwrite: replace an existing ``out``.
        progress: show a tqdm progress bar.

    Returns:
        The dataset folder.

    Raises:
        DatasetError: bad input with ``on_error="stop"``, or nothing to convert.
        FileExistsError: ``out`` exists and ``overwrite`` is false.
        ValueError: bad arguments.
    """
    root, out = Path(root), Path(out)
    errors = _check_request(root, out, subset, scale, on_error, overwrite)
    if categories is None:
        suffix = f"_{subset}"
        categories = sorted(
            p.name[: -len(suffix)] for p in (root / "Annotations").iterdir() if p.is_dir() and p.name.endswith(suffix)
        )
    categories = list(dict.fromkeys(categories))
    jobs, cuboids, lists = _plan_jobs(root, subset, categories, errors)
    if not jobs:
        raise DatasetError(f"{root}: nothing to convert (categories {categories})")

    counts: Counter[str] = Counter()
    generator: dict[str, Any] = {
        "converter": "nvsm.data.pascal3d.convert_pascal3d",
        "root": str(root),
        "subset": subset,
        "scale": scale,
        "categories": [c for c in categories if c in cuboids],
        "cuboid_ranges": cuboids,
        "cuboid_coverage": 0.99,
        "image_lists": lists,
        "filters": {"keep_truncated": keep_truncated, "keep_occluded": keep_occluded, "keep_difficult": keep_difficult},
        "on_error": on_error,
    }
    return write_conversion(
        out,
        "pascal3d",
        generator,
        jobs,
        lambda writer, job: _convert_image(
            root, subset, *job, scale, keep_truncated, keep_occluded, keep_difficult, writer, counts, errors
        ),
        errors,
        counts,
        nothing_kept=f"{root}: no object passed the filters; nothing written to {out}",
        overwrite=overwrite,
        progress=progress,
        unit="img",
        root=root,
    )


def _convert_image(
    root: Path,
    subset: str,
    cat: str,
    split: str,
    name: str,
    scale: float,
    keep_truncated: bool,
    keep_occluded: bool,
    keep_difficult: bool,
    writer: DatasetWriter,
    counts: Counter[str],
    errors: ErrorPolicy,
) -> None:
    ann_path = root / "Annotations" / f"{cat}_{subset}" / f"{name}.mat"
    record = read_annotation(ann_path)
    keep: list[PascalObject] = []
    for obj in record.objects:
        if obj.cls != cat:
            continue
        counts["objects"] += 1
        if obj.viewpoint is None:
            log.debug("%s: object %d has no viewpoint annotation; skipped", ann_path, obj.index)
            counts["no_viewpoint"] += 1
            continue
        if obj.viewpoint["distance"] is not None and obj.viewpoint["distance"] <= 0:
            log.info(
                "%s: object %d has distance %g (coarse viewpoint only); skipped",
                ann_path,
                obj.index,
                obj.viewpoint["distance"],
            )
            counts["no_distance"] += 1
            continue
        problem = _check_viewpoint(ann_path, obj)
        if problem:
            errors(problem)
            continue
        if (
            (obj.truncated and not keep_truncated)
            or (obj.occluded and not keep_occluded)
            or (obj.difficult and not keep_difficult)
        ):
            counts["filtered"] += 1
            continue
        keep.append(obj)
    if not keep:
        return
    img_path = _find_image(root / "Images" / f"{cat}_{subset}", name)
    image = open_image(img_path)
    if image.size != (record.width, record.height):
        raise DatasetError(
            f"{img_path}: image is {image.size[0]}x{image.size[1]} but {ann_path} says record.imgsize "
            f"{record.width}x{record.height}"
        )
    out_size = crop_size(cat, scale)
    for obj in keep:
        rec, crop = _object_record(cat, name, obj, scale, out_size, image)
        writer.add(rec, crop, split=split)
        counts["kept"] += 1
