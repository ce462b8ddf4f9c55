r"""Convert KITTI 3D object labels (cars) into the nvsm dataset format (:mod:`nvsm.data.format`).

Input layout (KITTI's object benchmark, training part)::

    <root>/image_2/<frame>.png     left colour camera
    <root>/label_2/<frame>.txt     one object a line, 15 fields (16 with a score)
    <root>/calib/<frame>.txt       P0..P3, R0_rect, ...; only P2 is used

Label fields: ``type truncated occluded alpha x1 y1 x2 y2 h w l x y z rotation_y``; ``(x, y, z)``
is the bottom centre of the 3D box in the rectified camera-0 frame (x right, y down, z forward,
metres), ``rotation_y`` the yaw about that frame's y axis (``ry = 0``: the car faces ``+x``).

**Kept objects**: ``Car`` with ``truncated <= max_truncation``, 2D box ``min(width, height) >=
min_box_side`` pixels, ``occluded`` in {0, 1, 2} (3 = unknown is dropped). KITTI's ``occluded`` becomes
the record's ``occlusion_level``. Ids and instances are ``<frame>_<k>``, ``k`` the 0-based line
index in the label file. Frames are split into ``train``/``test`` by a seeded random permutation of
all labelled frames (before filtering, so the split does not depend on the filter settings).

**Pose** (derived exactly, from rotations; not NeMo's formulas):

1. ``P2 = K [I | t]`` (rectified), so camera 2's frame is the rectified frame shifted by ``t``;
   the 3D box centre in it is ``c = location - (0, h/2, 0) + t``.
2. The object frame is PASCAL3D+'s (z up, front ``-y``). Its axes in KITTI's object frame
   (``ry = 0``: front ``+x``, up ``-y``) are ``M = [[0, -1, 0], [0, 0, -1], [1, 0, 0]]``
   (columns: images of ``x_p, y_p, z_p``); a point is ``X_cam = Ry(ry) M (s X_p) + c`` with
   ``s = metres_per_unit``.
3. The **virtual camera** sits at camera 2's centre and looks at ``c``: it is camera 2 turned by
   the smallest rotation ``V`` that takes its optical axis onto ``c`` (``V c / |c| = z``).
4. PASCAL's camera axes are KITTI's with y and z negated, ``F = diag(1, -1, -1)``, so the object's
   world-to-camera rotation is ``R = F V Ry(ry) M`` (``F V F`` is :func:`nvsm.geometry.ray_rotation`
   of the ray ``F c``: the car's rotation in camera 2's frame is ``R_cam = F Ry(ry) M`` and
   ``(azimuth, elevation, theta) =`` :func:`nvsm.geometry.camera_rotation_to_viewpoint` ``(R_cam, F c)``,
   the relation ``nvsm predict`` uses the other way round); distance ``|c| / s`` object units.

This gives the geometric elevation ``asin(c_y / |c|) > 0`` for a camera above the car (NeMo's
public code uses ``-asin``, a sign error), the azimuth ``ry + pi + atan2(c_z, c_x) (mod 2 pi)`` (NeMo's
formula, wrapped, and with camera 2's 6 cm offset: < 0.3 deg apart on the sample) and a small theta (the virtual
camera's roll about its axis relative to the
car's up direction; NeMo sets it to 0).

**Crop and its approximation.** As in NeMo the crop is cut from the real image: centred on the
projection ``P2 [c3d; 1]`` of the box centre and rescaled by :func:`nvsm.geometry.normalise_crop`
with the real focal ``P2[0, 0]`` and the distance ``|c| / s``. The record (pose, distance 5, focal
``3000 * scale``, principal at the crop centre) describes the virtual camera's view, which differs
from the crop in two ways:

* *Off-axis stretch.* The real image and the virtual camera's image agree at the crop centre, but
  around it the real image is the virtual one stretched by ``1/cos^2(phi)`` along the radial
  direction (from the image centre towards the car) and by ``1/cos(phi)`` across it, with no
  rotation (the smallest rotation makes this map's Jacobian symmetric), where ``phi`` is the angle
  between the optical axis and ``c``. KITTI's half field of view is ~41 deg; on the sample frames
  ``phi`` reaches 22 deg (stretches 1.17 and 1.08); cars near the image centre are nearly exact.
* *Distance normalisation* (NeMo's, shared with PASCAL3D+): the crop is the image at distance
  ``|c| / s`` rescaled, annotated as distance 5, so perspective foreshortening differs (most for
  near cars, ``|c| / s`` far from 5).

On the sample cars the object box projected from the record overlaps the exact reprojection of the
labelled 3D box into the crop with IoU 0.81-0.92; at the true distance and with the stretch applied
it is 0.98-0.995. Each record stores ``phi`` (``off_axis_deg``), both stretches and the true
distance in ``extra`` so that users can filter (e.g. ``off_axis_deg < 15``) or correct.

**Pixels.** KITTI/P2 pixel coordinates have pixel centres at integers; nvsm's continuous
coordinates have them at ``+0.5`` (see :mod:`nvsm.geometry`), so projected points and 2D boxes are
shifted by ``+0.5``.

Bad input (a label line with a wrong field count or a non-number, a missing or unreadable image or
calibration, a calibration without ``P2``) raises :class:`~nvsm.data.format.DatasetError` naming
the file (and line) with ``on_error="stop"``, or is logged and skipped (the line or the frame) with
``on_error="skip"``. The output is written atomically (:class:`~nvsm.data.format.DatasetWriter`).
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from nvsm.data.format import (
    Annotation,
    DatasetError,
    DatasetWriter,
    ErrorPolicy,
    crop_size,
    open_image,
    read_text_lines,
    write_conversion,
)
from nvsm.geometry import (
    CANONICAL_DISTANCE,
    CANONICAL_FOCAL,
    camera_rotation_to_viewpoint,
    normalise_crop,
    ray_rotation,
)

log = logging.getLogger(__name__)

LABEL_FIELDS = 15
"""Fields of a KITTI ground-truth label line (a 16th, the score, is accepted and kept)."""

KITTI_TO_PASCAL_OBJECT = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
"""``M``: PASCAL3D+ object axes (columns ``x_p, y_p, z_p``) in KITTI's object frame at ``ry = 0``."""

KITTI_TO_PASCAL_CAMERA = np.diag([1.0, -1.0, -1.0])
"""``F``: KITTI camera coordinates (y down, z forward) -> PASCAL3D+ camera coordinates (y up, looks along -z)."""

MIN_DEPTH_M = 1.0
"""Boxes whose centre is closer than this in front of the camera (metres) are skipped."""


@dataclass
class KittiLabel:
    """One line of a KITTI label file (``line`` is the 0-based line index)."""

    frame: str
    line: int
    type: str
    truncated: float
    occluded: int
    alpha: float
    bbox: tuple[float, float, float, float]
    dimensions: tuple[float, float, float]
    """``(h, w, l)`` metres."""
    location: tuple[float, float, float]
    """Bottom centre ``(x, y, z)``, rectified camera frame, metres."""
    rotation_y: float
    score: float | None = None

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        for k in ("bbox", "dimensions", "location"):
            d[k] = list(d[k])
        return d


def parse_label_line(text: str, frame: str, line: int, where: str) -> KittiLabel:
    """Parse one label line.

    Raises:
        DatasetError: wrong field count or a non-number; the message starts with ``where``.
    """
    parts = text.split()
    if len(parts) not in (LABEL_FIELDS, LABEL_FIELDS + 1):
        raise DatasetError(
            f"{where}: expected {LABEL_FIELDS} fields (or {LABEL_FIELDS + 1} with a score), got {len(parts)}"
        )
    try:
        v = [float(x) for x in parts[1:]]
    except ValueError as exc:
        raise DatasetError(f"{where}: not a number ({exc})") from None
    if not all(math.isfinite(x) for x in v):
        raise DatasetError(f"{where}: non-finite value")
    return KittiLabel(
        frame=frame,
        line=line,
        type=parts[0],
        truncated=v[0],
        occluded=int(v[1]),
        alpha=v[2],
        bbox=(v[3], v[4], v[5], v[6]),
        dimensions=(v[7], v[8], v[9]),
        location=(v[10], v[11], v[12]),
        rotation_y=v[13],
        score=v[14] if len(v) > 14 else None,
    )


def read_labels(path: str | Path, errors: ErrorPolicy | None = None) -> list[KittiLabel]:
    """Read a KITTI label file (blank lines are ignored).

    Args:
        path: ``label_2/<frame>.txt``.
        errors: how to treat a bad line (default: raise); with a ``skip`` policy the line is dropped.

    Raises:
        DatasetError: a missing file, or a bad line (naming the file and its 1-based line number).
    """
    path = Path(path)
    errors = errors or ErrorPolicy("stop")
    lines = read_text_lines(path, "label file")
    out = []
    for k, text in enumerate(lines):
        if not text.strip():
            continue
        try:
            out.append(parse_label_line(text, path.stem, k, where=f"{path}, line {k + 1}"))
        except DatasetError as exc:
            errors.caught(exc)
    return out


def read_p2(path: str | Path) -> np.ndarray:
    """The ``P2`` projection matrix ``(3, 4)`` of a KITTI calibration file.

    Raises:
        DatasetError: a missing file, no ``P2`` line, or a malformed one (naming the file and line).
    """
    path = Path(path)
    lines = read_text_lines(path, "calibration file")
    for k, text in enumerate(lines, 1):
        key, _, rest = text.partition(":")
        if key.strip() == "P2":
            try:
                vals = [float(x) for x in rest.split()]
            except ValueError:
                raise DatasetError(f"{path}, line {k}: P2 has a non-number") from None
            if len(vals) != 12 or not all(math.isfinite(x) for x in vals):
                raise DatasetError(f"{path}, line {k}: P2 needs 12 finite numbers, got {len(vals)}")
            p2 = np.array(vals).reshape(3, 4)
            k_ = p2[:, :3]
            if (
                abs(k_[1, 0]) + abs(k_[2, 0]) + abs(k_[2, 1]) > 1e-9
                or abs(k_[2, 2] - 1) > 1e-9
                or k_[0, 0] <= 0
                or k_[1, 1] <= 0
            ):
                raise DatasetError(f"{path}, line {k}: P2 is not a rectified projection K [I | t]")
            return p2
    raise DatasetError(f"{path}: no P2 line")


def kitti_box_corners(label: KittiLabel) -> np.ndarray:
    """The 8 corners ``(8, 3)`` of a label's 3D box in the rectified camera frame (KITTI devkit)."""
    h, w, length = label.dimensions
    x = np.array([1, 1, -1, -1, 1, 1, -1, -1]) * length / 2
    y = np.array([0, 0, 0, 0, -1, -1, -1, -1]) * h
    z = np.array([1, -1, -1, 1, 1, -1, -1, 1]) * w / 2
    c, s = math.cos(label.rotation_y), math.sin(label.rotation_y)
    ry = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return (ry @ np.stack([x, y, z])).T + np.asarray(label.location)


def _rot_y(phi: float) -> np.ndarray:
    c, s = math.cos(phi), math.sin(phi)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def look_at_rotation(direction: np.ndarray) -> np.ndarray:
    """The smallest rotation ``V`` with ``V d / |d| = (0, 0, 1)`` in KITTI's camera axes (``d`` must
    not point backwards): :func:`nvsm.geometry.ray_rotation` seen through ``F``, ``V = F W(F d) F``."""
    f = KITTI_TO_PASCAL_CAMERA
    try:
        return f @ ray_rotation(f @ np.asarray(direction, dtype=np.float64)).numpy() @ f
    except ValueError as exc:
        raise ValueError(f"direction {direction}: {exc}") from None


@dataclass
class CarView:
    """A KITTI car's pose in the PASCAL3D+ convention, relative to its virtual camera.

    Attributes:
        azimuth, elevation, theta: radians (:func:`nvsm.geometry.rotation_to_angles` ranges).
        distance: ``|c| / metres_per_unit``, object units.
        distance_m: ``|c|`` metres (camera 2 centre to box centre).
        principal: ``(u, v)`` nvsm pixel coordinates of the box centre in the real image.
        rotation: ``(3, 3)`` object-to-virtual-camera rotation (PASCAL3D+ axes).
        off_axis: angle (radians) between camera 2's optical axis and the box centre.
    """

    azimuth: float
    elevation: float
    theta: float
    distance: float
    distance_m: float
    principal: tuple[float, float]
    rotation: np.ndarray
    off_axis: float

    @property
    def stretch_radial(self) -> float:
        """Real-image scale over the virtual camera's at the crop centre, radially: ``1/cos^2``."""
        return 1.0 / math.cos(self.off_axis) ** 2

    @property
    def stretch_tangential(self) -> float:
        """The same across the radial direction: ``1/cos``."""
        return 1.0 / math.cos(self.off_axis)


def car_view(label: KittiLabel, p2: np.ndarray, metres_per_unit: float = 4.0) -> CarView:
    """The PASCAL3D+ pose of a labelled car seen by its virtual camera (see the module docstring).

    Raises:
        ValueError: the box centre is not in front of the camera, or ``metres_per_unit <= 0``.
    """
    if not metres_per_unit > 0:
        raise ValueError(f"metres_per_unit: must be positive, got {metres_per_unit}")
    k = p2[:, :3]
    t = np.linalg.solve(k, p2[:, 3])  # P2 = K [I | t]
    h = label.dimensions[0]
    c3d = np.asarray(label.location, dtype=np.float64) - np.array([0.0, h / 2.0, 0.0])
    c = c3d + t  # box centre in camera 2's frame
    if c[2] < MIN_DEPTH_M:
        raise ValueError(f"box centre {c.round(3).tolist()} is not in front of the camera")
    uvw = p2 @ np.append(c3d, 1.0)
    principal = (float(uvw[0] / uvw[2] + 0.5), float(uvw[1] / uvw[2] + 0.5))
    # the car in camera 2's frame (PASCAL3D+ camera axes), then seen from the ray to its centre
    rot_cam = KITTI_TO_PASCAL_CAMERA @ _rot_y(label.rotation_y) @ KITTI_TO_PASCAL_OBJECT
    angles, rot_t = camera_rotation_to_viewpoint(rot_cam, KITTI_TO_PASCAL_CAMERA @ c)
    a, e, th = angles.tolist()
    rot = rot_t.numpy()
    dist = float(np.linalg.norm(c))
    return CarView(
        azimuth=a,
        elevation=e,
        theta=th,
        distance=dist / metres_per_unit,
        distance_m=dist,
        principal=principal,
        rotation=rot,
        off_axis=math.acos(min(1.0, c[2] / dist)),
    )


def split_frames(frames: list[str], test_fraction: float, seed: int) -> dict[str, list[str]]:
    """Seeded random split of frame names into ``{"train": [...], "test": [...]}`` (each sorted).

    The test part has ``round(test_fraction * n)`` frames, at least one when ``test_fraction > 0``
    and at most ``n - 1`` when ``n > 1``.
    """
    if not 0 <= test_fraction < 1:
        raise ValueError(f"test_fraction: must lie in [0, 1), got {test_fraction}")
    frames = sorted(frames)
    n = len(frames)
    n_test = int(round(test_fraction * n))
    if test_fraction > 0 and n > 1:
        n_test = min(max(n_test, 1), n - 1)
    perm = np.random.default_rng(seed).permutation(n)
    test = {frames[i] for i in perm[:n_test]}
    return {"train": [f for f in frames if f not in test], "test": sorted(test)}


def _list_frames(root: Path, out: Path, scale: float, metres_per_unit: float, overwrite: bool) -> list[str]:
    """The frames of a KITTI object folder (its ``label_2/*.txt``, sorted), after refusing bad
    arguments and an output the writer would refuse.

    Raises:
        ValueError: a non-positive ``scale`` or ``metres_per_unit``.
        DatasetError: no ``label_2`` folder, or no label file in it.
        FileExistsError: ``out`` exists and ``overwrite`` is false.
    """
    if not scale > 0 or not metres_per_unit > 0:
        raise ValueError(f"scale and metres_per_unit must be positive, got {scale}, {metres_per_unit}")
    label_dir = root / "label_2"
    if not label_dir.is_dir():
        raise DatasetError(f"{label_dir}: not found; is {root} a KITTI object folder (image_2, label_2, calib)?")
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out}: exists; pass --overwrite to replace it")
    frames = sorted(p.stem for p in label_dir.glob("*.txt"))
    if not frames:
        raise DatasetError(f"{label_dir}: no label files")
    return frames


def convert_kitti(
    root: str | Path,
    out: str | Path,
    scale: float = 1.0,
    min_box_side: float = 100,
    max_truncation: float = 0.2,
    metres_per_unit: float = 4.0,
    test_fraction: float = 0.25,
    seed: int = 0,
    on_error: str = "stop",
    overwrite: bool = False,
    progress: bool = True,
) -> Path:
    """Convert KITTI car labels into an nvsm dataset of NeMo-normalised crops (category ``car``).

    Args:
        root: folder with ``image_2``, ``label_2`` and ``calib``.
        out: the dataset folder to write.
        scale: crop scale (1: NeMo's 256 x 672 car crop and focal 3000).
        min_box_side: minimum 2D box side in pixels (NeMo: 100).
        max_truncation: maximum KITTI truncation (NeMo: 0.2).
        metres_per_unit: metres per object unit (a ~4 m car is ~1 unit, like PASCAL3D+'s CAD).
        test_fraction: fraction of frames in the ``test`` split.
        seed: seed of the frame split.
        on_error: ``"stop"`` (raise) or ``"skip"`` (warn naming the file and line, continue).
        overwrite: replace an existing ``out``.
        progress: show a tqdm progress bar.

    Returns:
        The dataset folder.

    Raises:
        DatasetError: bad input with ``on_error="stop"``, no ``label_2`` folder, or no car kept.
        FileExistsError: ``out`` exists and ``overwrite`` is false.
        ValueError: bad arguments.
    """
    root, out = Path(root), Path(out)
    errors = ErrorPolicy(on_error)
    frames = _list_frames(root, out, scale, metres_per_unit, overwrite)
    splits = split_frames(frames, test_fraction, seed)
    split_of = {f: s for s, fs in splits.items() for f in fs}
    out_size = crop_size("car", scale)
    counts: Counter[str] = Counter()
    generator: dict[str, Any] = {
        "converter": "nvsm.data.kitti.convert_kitti",
        "root": str(root),
        "scale": scale,
        "min_box_side": min_box_side,
        "max_truncation": max_truncation,
        "occluded_levels": [0, 1, 2],
        "metres_per_unit": metres_per_unit,
        "test_fraction": test_fraction,
        "seed": seed,
        "frames": splits,
        "on_error": on_error,
    }
    return write_conversion(
        out,
        "kitti",
        generator,
        frames,
        lambda writer, frame: _convert_frame(root, frame, split_of[frame], generator, out_size, writer, counts, errors),
        errors,
        counts,
        nothing_kept=f"{root}: no car passed the filters; nothing written to {out}",
        overwrite=overwrite,
        progress=progress,
        unit="frame",
        root=root,
    )


def _convert_frame(
    root: Path,
    frame: str,
    split: str,
    settings: dict[str, Any],
    out_size: tuple[int, int],
    writer: DatasetWriter,
    counts: Counter[str],
    errors: ErrorPolicy,
) -> None:
    """Write the kept cars of KITTI frame ``frame`` into ``split``, with the filters and scale of
    ``settings`` (:func:`convert_kitti`'s recorded ``generator``), counting what is left out."""
    label_path = root / "label_2" / f"{frame}.txt"
    keep = []
    for lab in read_labels(label_path, errors):
        if lab.type != "Car":
            continue
        counts["cars"] += 1
        x1, y1, x2, y2 = lab.bbox
        if lab.occluded not in (0, 1, 2):
            counts["occlusion_unknown"] += 1
        elif lab.truncated > settings["max_truncation"]:
            counts["truncated"] += 1
        elif min(x2 - x1, y2 - y1) < settings["min_box_side"]:
            counts["small"] += 1
        else:
            keep.append(lab)
    if not keep:
        return
    p2 = read_p2(root / "calib" / f"{frame}.txt")
    image = open_image(root / "image_2" / f"{frame}.png")
    h, w = out_size
    for lab in keep:
        where = f"{label_path}, line {lab.line + 1}"
        try:
            view = car_view(lab, p2, settings["metres_per_unit"])
        except ValueError as exc:
            log.info("%s: skipped (%s)", where, exc)
            counts["behind_camera"] += 1
            continue
        bbox_src = tuple(float(b) + 0.5 for b in lab.bbox)
        crop, info = normalise_crop(
            image, view.principal, view.distance, float(p2[0, 0]), out_size, bbox_src, out_scale=settings["scale"]
        )
        rid = f"{frame}_{lab.line}"
        rec = Annotation(
            id=rid,
            image="",
            category="car",
            azimuth=view.azimuth,
            elevation=view.elevation,
            theta=view.theta,
            distance=CANONICAL_DISTANCE,
            focal=CANONICAL_FOCAL * settings["scale"],
            principal=[w / 2.0, h / 2.0],
            bbox=[float(b) for b in info.bbox],  # type: ignore[union-attr]
            height=h,
            width=w,
            instance=rid,
            source="kitti",
            occlusion_level=lab.occluded,
            extra={
                "label": lab.to_dict(),
                "source_principal": list(view.principal),
                "source_bbox": list(bbox_src),
                "source_distance": view.distance,
                "source_focal": float(p2[0, 0]),
                "distance_m": view.distance_m,
                "crop_scale": info.scale,
                "off_axis_deg": math.degrees(view.off_axis),
                "stretch_radial": view.stretch_radial,
                "stretch_tangential": view.stretch_tangential,
            },
        )
        writer.add(rec, crop, split=split)
        counts["kept"] += 1
