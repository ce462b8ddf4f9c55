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
"""

from __future__ import annotations

import logging
import math
import re
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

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
from nvsm.geometry import CANONICAL_DISTANCE, CANONICAL_FOCAL, normalise_crop
from nvsm.io import UnsafeFileError, open_regular
from nvsm.mesh import cuboid_dimensions_from_points

log = logging.getLogger(__name__)

SPLIT_LISTS: dict[str, str] = {"train": "train", "test": "val"}
"""Our split name -> the suffix of PASCAL3D+'s ``Image_sets/<cat>_imagenet_<suffix>.txt``."""

IMAGE_EXTENSIONS = (".JPEG", ".jpg", ".jpeg", ".JPG", ".png", ".PNG")
"""Image file extensions tried, in this order."""

VIEWPOINT_FIELDS = ("azimuth", "elevation", "theta", "distance", "focal", "px", "py", "viewport")
"""Viewpoint fields every annotated object must have."""


# --------------------------------------------------------------------------------------------
# OFF meshes
# --------------------------------------------------------------------------------------------


def load_off(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read an OFF mesh (PASCAL3D+'s CAD format).

    Accepts the header ``OFF`` on its own line or followed by the counts (``OFF 8 12 0``), ``#``
    comments and blank lines, and polygon faces (triangulated as fans); extra per-face values
    (colours) are ignored.

    Args:
        path: the ``.off`` file.

    Returns:
        ``vertices`` ``(N, 3)`` float64 and ``faces`` ``(M, 3)`` int64 (0-based vertex indices).

    Raises:
        DatasetError: a missing file or a malformed mesh; the message names the file (and line).
    """
    path = Path(path)
    text = read_text_lines(path, "OFF file")
    lines = [(i, ln.split("#", 1)[0].strip()) for i, ln in enumerate(text, 1)]
    lines = [(i, ln) for i, ln in lines if ln]
    if not lines or not lines[0][1].startswith("OFF"):
        raise DatasetError(f"{path}: not an OFF file (the first line must start with 'OFF')")
    head = lines[0][1][3:].split()
    body = lines[1:]
    if not head:
        if not body:
            raise DatasetError(f"{path}: OFF header lacks the vertex/face counts")
        lineno, counts_line = body[0]
        head = counts_line.split()
        body = body[1:]
    else:
        lineno = lines[0][0]
    try:
        nv, nf = int(head[0]), int(head[1])
    except (ValueError, IndexError):
        raise DatasetError(
            f"{path}:{lineno}: expected 'n_vertices n_faces [n_edges]', got {' '.join(head)!r}"
        ) from None
    if nv < 0 or nf < 0:
        raise DatasetError(f"{path}:{lineno}: negative counts {nv} {nf}")
    if len(body) < nv + nf:
        raise DatasetError(
            f"{path}: truncated: header announces {nv} vertices and {nf} faces, file has {len(body)} data lines"
        )
    verts = np.empty((nv, 3), dtype=np.float64)
    for k in range(nv):
        i, ln = body[k]
        parts = ln.split()
        try:
            if len(parts) < 3:
                raise ValueError
            verts[k] = [float(x) for x in parts[:3]]
        except ValueError:
            raise DatasetError(f"{path}:{i}: vertex {k}: expected 3 numbers, got {ln!r}") from None
    if not np.isfinite(verts).all():
        raise DatasetError(f"{path}: vertices contain NaN or inf")
    faces: list[list[int]] = []
    for k in range(nf):
        i, ln = body[nv + k]
        toks = ln.split()
        try:
            n = int(toks[0])
            idx = [int(t) for t in toks[1 : 1 + n]]
        except (ValueError, IndexError):
            raise DatasetError(f"{path}:{i}: face {k}: expected 'n i1 ... in', got {ln!r}") from None
        if n < 3 or len(idx) < n:
            raise DatasetError(f"{path}:{i}: face {k}: expected 'n i1 ... in' with n >= 3, got {ln!r}")
        if min(idx) < 0 or max(idx) >= nv:
            raise DatasetError(f"{path}:{i}: face {k}: vertex index out of range [0, {nv})")
        faces.extend([idx[0], idx[j], idx[j + 1]] for j in range(1, len(idx) - 1))
    return verts, np.asarray(faces, dtype=np.int64).reshape(-1, 3)


def category_cuboid_ranges(cad_dir: str | Path, coverage: float = 0.99) -> tuple[tuple[float, float], ...]:
    """The cuboid box of a category from its CAD models ``<cad_dir>/NN.off``.

    Only files named by digits (``01.off``, ``02.off``, ...) are read, as in NeMo.

    Raises:
        DatasetError: no CAD folder or no models in it, or a malformed model (naming the file).
    """
    cad_dir = Path(cad_dir)
    if not cad_dir.is_dir():
        raise DatasetError(f"{cad_dir}: CAD folder not found")
    files = sorted(p for p in cad_dir.iterdir() if re.fullmatch(r"\d+\.off", p.name))
    if not files:
        raise DatasetError(f"{cad_dir}: no CAD models (NN.off) found")
    return cuboid_dimensions_from_points([load_off(p)[0] for p in files], coverage)


# --------------------------------------------------------------------------------------------
# .mat annotations
# --------------------------------------------------------------------------------------------


def _plain(x: Any) -> Any:
    """Turn what ``scipy.io.loadmat`` returns (with any ``squeeze_me``/``struct_as_record``) into
    Python values: structs -> dict, struct arrays and cells -> list, 1-element arrays -> scalar,
    empty arrays -> ``None``, char arrays -> ``str``, numeric arrays -> 1-D float arrays."""
    from scipy.io.matlab import mat_struct

    if isinstance(x, mat_struct):
        return {k: _plain(getattr(x, k)) for k in x._fieldnames}
    if isinstance(x, np.ndarray):
        if x.dtype.names is not None:
            items = [{k: _plain(e[k]) for k in x.dtype.names} for e in x.reshape(-1)]
            return items[0] if len(items) == 1 else items
        if x.size == 0:
            return None
        if x.dtype.kind == "O":
            items = [_plain(e) for e in x.reshape(-1)]
            return items[0] if len(items) == 1 else items
        if x.dtype.kind in "US":
            return "".join(str(e) for e in x.reshape(-1))
        if x.size == 1:
            return x.reshape(-1)[0].item()
        return x.astype(np.float64).reshape(-1)
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, bytes):
        return x.decode()
    return x


@dataclass
class PascalObject:
    """One object of a PASCAL3D+ record (values as stored, except ``index`` which is 0-based).

    ``viewpoint`` is ``None`` for an object without viewpoint annotation, else a dict with at least
    :data:`VIEWPOINT_FIELDS` (degrees for the angles, MATLAB pixel coordinates for ``px, py``).
    """

    index: int
    cls: str
    bbox: tuple[float, float, float, float] | None
    cad_index: int | None
    truncated: bool
    occluded: bool
    difficult: bool
    viewpoint: dict[str, float] | None


@dataclass
class PascalRecord:
    """The parts of a PASCAL3D+ ``record`` the converter uses."""

    path: Path
    width: int
    height: int
    objects: list[PascalObject] = field(default_factory=list)


def _number(v: Any) -> float | None:
    if v is None:
        return None
    try:
        return float(np.asarray(v, dtype=np.float64).reshape(-1)[0])
    except (TypeError, ValueError, IndexError):
        return None


def _flag(v: Any) -> bool:
    return bool(v) if isinstance(v, (int, float, bool)) else False


def parse_record(raw: Any, path: str | Path = "<record>") -> PascalRecord:
    """Parse the ``record`` variable of a PASCAL3D+ ``.mat`` file, as returned by ``loadmat`` with
    any ``squeeze_me`` / ``struct_as_record`` options.

    Viewpoint fields that are missing or empty become ``None`` (the converter rejects such objects
    only if they are of the category being converted).

    Raises:
        DatasetError: a structural problem (no ``imgsize`` or ``objects``, objects without a
            ``viewpoint`` field, a malformed ``bbox``).
    """
    path = Path(path)
    rec = _plain(raw)
    if isinstance(rec, list) and len(rec) == 1:
        rec = rec[0]
    if not isinstance(rec, dict):
        raise DatasetError(f"{path}: 'record' is not a struct")
    size = rec.get("imgsize")
    if size is None or np.size(size) < 2:
        raise DatasetError(f"{path}: record.imgsize missing or malformed")
    size = np.asarray(size, dtype=np.float64).reshape(-1)
    objs = rec.get("objects")
    if objs is None:
        raise DatasetError(f"{path}: record.objects missing")
    if isinstance(objs, dict):
        objs = [objs]
    out = PascalRecord(path=path, width=int(size[0]), height=int(size[1]))
    for k, o in enumerate(objs):
        if not isinstance(o, dict):
            raise DatasetError(f"{path}: record.objects({k + 1}) is not a struct")
        if "viewpoint" not in o:
            raise DatasetError(f"{path}: record.objects({k + 1}) has no viewpoint field")
        vp = o["viewpoint"]
        if vp is not None:
            if not isinstance(vp, dict):
                raise DatasetError(f"{path}: record.objects({k + 1}).viewpoint is not a struct")
            # a missing or empty field becomes None; _check_viewpoint rejects it for kept objects only
            vp = {f: _number(vp.get(f)) for f in VIEWPOINT_FIELDS}
        bbox = o.get("bbox")
        bbox_t = None
        if bbox is not None:
            b = np.asarray(bbox, dtype=np.float64).reshape(-1)
            if b.size != 4:
                raise DatasetError(f"{path}: record.objects({k + 1}).bbox needs 4 values, got {b.size}")
            bbox_t = tuple(float(v) for v in b)
        cad = _number(o.get("cad_index"))
        out.objects.append(
            PascalObject(
                index=k,
                cls=str(o.get("class") or ""),
                bbox=bbox_t,  # type: ignore[arg-type]
                cad_index=None if cad is None or not math.isfinite(cad) else int(cad),
                truncated=_flag(o.get("truncated")),
                occluded=_flag(o.get("occluded")),
                difficult=_flag(o.get("difficult")),
                viewpoint=vp,
            )
        )
    return out


def read_annotation(path: str | Path) -> PascalRecord:
    """Read and parse a PASCAL3D+ ``.mat`` annotation file.

    Raises:
        DatasetError: a missing, unreadable or malformed file (the message names it).
    """
    import scipy.io

    path = Path(path)
    try:
        with open_regular(path, "annotation") as fh:
            mat = scipy.io.loadmat(fh, squeeze_me=True, struct_as_record=False)
    except FileNotFoundError:
        raise DatasetError(f"{path}: annotation not found") from None
    except UnsafeFileError as exc:
        raise DatasetError(str(exc)) from None
    except Exception as exc:  # scipy raises ValueError, TypeError, MatReadError, ... on bad files
        raise DatasetError(f"{path}: cannot read .mat file ({type(exc).__name__}: {exc})") from exc
    if "record" not in mat:
        raise DatasetError(f"{path}: no 'record' variable")
    return parse_record(mat["record"], path)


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
    if subset != "imagenet":
        raise ValueError(f"subset: only 'imagenet' is supported (NeMo's choice), got {subset!r}")
    if not scale > 0:
        raise ValueError(f"scale: must be positive, got {scale}")
    errors = ErrorPolicy(on_error)
    if not (root / "Annotations").is_dir():
        raise DatasetError(f"{root / 'Annotations'}: not found; is {root} a PASCAL3D+ release?")
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out}: exists; pass --overwrite to replace it")
    if categories is None:
        suffix = f"_{subset}"
        categories = sorted(
            p.name[: -len(suffix)] for p in (root / "Annotations").iterdir() if p.is_dir() and p.name.endswith(suffix)
        )
    categories = list(dict.fromkeys(categories))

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
