"""Poses of photos on disk, one record per object: what ``nvsm predict`` runs (on :mod:`nvsm.api`).

Inputs are *jobs*: an image file, an optional box ``(x0, y0, x1, y1)`` in its pixels (the whole
image when absent) and an optional focal length in pixels (the default field of view of
:func:`nvsm.api.default_focal` when absent). They come from image files and folders
(:func:`jobs_from_paths`: a folder's images sorted by name, not recursive) or from a boxes file
(:func:`read_boxes`: JSON lines ``{"image": PATH, "box": [x0, y0, x1, y1]}``, optionally with
``"focal"``; several lines may name one image; relative paths are relative to the boxes file's folder).

Each job succeeds or fails on its own (:func:`predict_jobs`): an unreadable or truncated file, a
decompression bomb (Pillow's ``DecompressionBombError``), an image or box too small to see a pose
(:data:`nvsm.api.MIN_BOX_SIDE`) or a box outside the image gives that job a record with ``error``,
and the other jobs are still predicted. Records are written as JSON lines or CSV (:func:`write_results`).
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from nvsm.api import LoadedRun, PreparedCrop, as_pil
from nvsm.io import json_text, write_text
from nvsm.viz import draw_cuboid_in_camera

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".gif", ".tif", ".tiff", ".webp", ".ppm")
"""File suffixes (any case) taken from a folder."""

CSV_FIELDS = (
    "image",
    "x0",
    "y0",
    "x1",
    "y1",
    "azimuth_deg",
    "elevation_deg",
    "theta_deg",
    "distance",
    "confidence",
    "failed",
    "focal",
    "crop_distance",
    *(f"r{i}{j}" for i in range(3) for j in range(3)),
    "detector_score",
    "detector_label",
    "viz",
    "error",
)
"""Columns of a CSV output (``rIJ``: the camera-frame rotation, PASCAL3D+ camera axes)."""


@dataclass
class PhotoJob:
    """One object to predict: ``image`` file, optional ``box`` and ``focal``, and ``where`` it came
    from (for messages)."""

    image: Path
    box: tuple[float, float, float, float] | None = None
    focal: float | None = None
    where: str = ""


def jobs_from_paths(
    paths: Sequence[str | Path], box: Sequence[float] | None = None, focal: float | None = None
) -> list[PhotoJob]:
    """One job per image file; a folder gives its images (:data:`IMAGE_SUFFIXES`), sorted by name.

    Raises:
        ValueError: a path that does not exist, or a folder without images.
    """
    jobs = []
    for p in map(Path, paths):
        if p.is_dir():
            files = sorted(f for f in p.iterdir() if f.is_file() and f.suffix.lower() in IMAGE_SUFFIXES)
            if not files:
                raise ValueError(f"{p}: no images ({', '.join(IMAGE_SUFFIXES)}) in this folder")
            jobs += [PhotoJob(f, _box(box), focal, str(f)) for f in files]
        elif p.exists():
            jobs.append(PhotoJob(p, _box(box), focal, str(p)))
        else:
            raise ValueError(f"{p}: no such file or folder")
    return jobs


def _box(box) -> tuple[float, float, float, float] | None:
    return None if box is None else tuple(float(b) for b in box)  # type: ignore[return-value]


def read_boxes(path: str | Path, focal: float | None = None) -> list[PhotoJob]:
    """Jobs from a boxes file (JSON lines ``{"image": PATH, "box": [x0, y0, x1, y1], "focal": PX}``,
    ``box`` and ``focal`` optional; blank lines skipped). ``focal`` is the default for lines without one.

    Raises:
        ValueError: an unreadable file, a line that is not such an object (naming the file and line),
            or a file without lines.
    """
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: cannot read the boxes file ({exc})") from None
    jobs = []
    for k, text in enumerate(lines, 1):
        if not text.strip():
            continue
        where = f"{path}, line {k}"
        try:
            row = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f"{where}: not JSON ({exc.msg})") from None
        if not isinstance(row, dict) or not isinstance(row.get("image"), str) or not row["image"]:
            raise ValueError(f'{where}: expected {{"image": PATH, "box": [x0, y0, x1, y1]}}')
        b = row.get("box")
        if b is not None and not (isinstance(b, list) and len(b) == 4 and all(_number(x) for x in b)):
            raise ValueError(f"{where}: box must be [x0, y0, x1, y1] numbers, got {b!r}")
        f = row.get("focal", focal)
        if f is not None and not (_number(f) and f > 0):
            raise ValueError(f"{where}: focal must be a positive number of pixels, got {f!r}")
        img = Path(row["image"])
        img = img if img.is_absolute() else path.parent / img
        jobs.append(PhotoJob(img, _box(b), None if f is None else float(f), where))
    if not jobs:
        raise ValueError(f"{path}: no boxes")
    return jobs


def _number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def check_output(path: str | Path | None) -> Path | None:
    """Refuse an output path that cannot be written as results, before any work.

    Raises:
        ValueError: a suffix other than ``.jsonl``/``.csv``, an existing folder, or a parent that
            cannot be created or written.
    """
    if path is None:
        return None
    p = Path(path)
    if p.suffix.lower() not in (".jsonl", ".csv"):
        raise ValueError(f"--out {p}: must end in .jsonl or .csv")
    if p.is_dir():
        raise ValueError(f"--out {p}: is a folder")
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"--out {p}: cannot create its folder ({exc})") from None
    if not os.access(p.parent, os.W_OK):
        raise ValueError(f"--out {p}: its folder is not writable")
    return p


def predict_jobs(
    run: LoadedRun,
    jobs: Sequence[PhotoJob],
    device: str | None = None,
    viz: str | Path | None = None,
    progress: bool = True,
) -> list[dict[str, Any]]:
    """Predict every job; one record per job, in order.

    A record holds ``image``, ``box`` (the box used; ``null`` in an error record without one) and
    either the prediction
    (:meth:`nvsm.api.PosePrediction.to_dict`, plus ``viz``: the overlay's path when ``viz`` is given)
    or ``error`` (a message naming the image). With ``viz``, each image with a prediction gets one
    overlay ``<stem>_pose.png`` (``<stem>_<n>_pose.png`` when names repeat) drawing, on the original
    photo, each fitted cuboid (front face green) and its box (yellow).

    The crops go through the backbone and the pose fitting in batches of ``run.pose_config.batch_size``
    (a progress bar counts the photos when ``progress`` and there are several); with several jobs,
    the photos per second (reading the images to drawing the overlays) are logged at the end.

    Raises:
        ValueError: a bad device (before any work).
    """
    from tqdm import tqdm

    start = time.perf_counter()
    records: list[dict[str, Any]] = [
        {"image": str(j.image), "box": None if j.box is None else list(j.box)} for j in jobs
    ]
    prepared: dict[int, PreparedCrop] = {}
    cache: tuple[Path, Any] | None = None  # the last image read (jobs of one image are usually adjacent)
    for i, job in enumerate(tqdm(jobs, desc="crops", disable=not progress, leave=False)):
        try:
            if cache is None or cache[0] != job.image:
                try:
                    cache = (job.image, as_pil(job.image))
                except (ValueError, TypeError) as exc:
                    cache = (job.image, exc)
            if isinstance(cache[1], Exception):
                raise cache[1]
            prepared[i] = run.prepare(cache[1], job.box, job.focal)
        except (ValueError, TypeError) as exc:
            msg = str(exc) if str(job.image) in str(exc) else f"{job.image}: {exc}"
            log.error("%s", msg)
            records[i]["error"] = msg
    cache = None
    order = sorted(prepared)
    bs = max(1, run.pose_config.batch_size)
    bar = tqdm(total=len(order), desc="poses", unit="photo", disable=not progress or len(order) < 2)
    for s in range(0, len(order), bs):
        idx = order[s : s + bs]
        try:
            preds = run.predict_prepared([prepared[i] for i in idx], device)
        except (ValueError, RuntimeError) as exc:  # a batch never lost: one at a time
            if "device" in str(exc):
                raise
            log.warning("pose batch failed (%s); retrying image by image", exc)
            preds = []
            for i in idx:
                try:
                    preds += run.predict_prepared([prepared[i]], device)
                except (ValueError, RuntimeError) as exc1:
                    log.error("%s: pose estimation failed (%s)", jobs[i].image, exc1)
                    records[i]["error"] = f"{jobs[i].image}: pose estimation failed ({exc1})"
                    preds.append(None)
        for i, p in zip(idx, preds):
            if p is not None:
                records[i].update(p.to_dict())
                records[i]["prediction"] = p
        bar.update(len(idx))
    bar.close()
    if viz is not None:
        draw_overlays(run, jobs, records, Path(viz))
    if len(jobs) > 1:
        secs = max(time.perf_counter() - start, 1e-9)
        n = len({j.image for j in jobs})
        log.info("%d photos (%d boxes) in %.1f s: %.2f photos/s", n, len(jobs), secs, n / secs)
    for r in records:
        r.pop("prediction", None)
    return records


def draw_overlays(run: LoadedRun, jobs: Sequence[PhotoJob], records: list[dict[str, Any]], out: Path) -> None:
    """Write one overlay per image with predictions into ``out`` and set each record's ``viz``."""
    out.mkdir(parents=True, exist_ok=True)
    by_image: dict[Path, list[int]] = {}
    for i, job in enumerate(jobs):
        if "prediction" in records[i]:
            by_image.setdefault(job.image, []).append(i)
    used: dict[str, int] = {}
    ranges = run.model.mesh.ranges
    for image, idx in by_image.items():
        n = used.get(image.stem, 0)
        used[image.stem] = n + 1
        name = f"{image.stem}_pose.png" if n == 0 else f"{image.stem}_{n}_pose.png"
        try:
            img = as_pil(image)
            for i in idx:
                p = records[i]["prediction"]
                img = draw_cuboid_in_camera(img, ranges, p.rotation, p.translation, p.camera, p.box)
            img.save(out / name)
        except (ValueError, OSError) as exc:
            log.error("%s: could not draw the overlay (%s)", image, exc)
            continue
        for i in idx:
            records[i]["viz"] = str(out / name)


def write_results(records: Sequence[dict[str, Any]], path: str | Path) -> Path:
    """Write records as JSON lines (``.jsonl``) or CSV (``.csv``, columns :data:`CSV_FIELDS`),
    atomically (a temporary file renamed into place)."""
    path = Path(path)
    if path.suffix.lower() == ".csv":
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=list(CSV_FIELDS), extrasaction="ignore")
        w.writeheader()
        for r in records:
            row = dict(r)
            if r.get("box") is not None:
                row.update(zip(("x0", "y0", "x1", "y1"), r["box"]))
            if r.get("rotation") is not None:
                row.update({f"r{i}{j}": r["rotation"][i][j] for i in range(3) for j in range(3)})
            w.writerow(row)
        text = buf.getvalue()
    else:
        text = "".join(json_text(r) + "\n" for r in records)
    return write_text(path, text, "predictions")  # atomic; a failed write names the file and leaves nothing
