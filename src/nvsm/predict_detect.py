"""``nvsm predict --detect``: the boxes of photo jobs found by a detector, then each object's pose.

Every job without a box (an image file or a folder's image, :func:`nvsm.predict.jobs_from_paths`)
becomes one job per object the detector (:class:`nvsm.detect.Detector`) finds in its photo, each
with that object's box; the poses are then predicted as for boxes given by hand
(:func:`nvsm.predict.predict_jobs`, so ``--viz`` draws every object's cuboid on its photo), and each
record gains the detector's ``detector_score`` and ``detector_label`` (its COCO class). A photo in
which nothing is found gets one record with ``box: null`` and an ``error`` saying so; an unreadable
photo gets the error record :func:`~nvsm.predict.predict_jobs` gives it.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from nvsm.api import MIN_BOX_SIDE, LoadedRun, as_pil
from nvsm.detect import Detector
from nvsm.predict import PhotoJob, predict_jobs

log = logging.getLogger(__name__)


def detect_jobs(
    detector: Detector, jobs: Sequence[PhotoJob], progress: bool = True
) -> list[tuple[PhotoJob, dict[str, Any]] | dict[str, Any]]:
    """One entry per object found in each job's photo, in the jobs' order and best score first:
    ``(job with the object's box, {"detector_score", "detector_label"})``; a photo where nothing was
    found gives its error record instead, and an unreadable photo its job unchanged (with ``{}``)."""
    from tqdm import tqdm

    out: list[tuple[PhotoJob, dict[str, Any]] | dict[str, Any]] = []
    for job in tqdm(jobs, desc="detect", disable=not progress, leave=False):
        try:
            img = as_pil(job.image)
        except (ValueError, TypeError):
            out.append((job, {}))  # predict_jobs gives it the error record naming the file
            continue
        found = detector(img, min_side=MIN_BOX_SIDE)
        if not found:
            cfg = detector.config
            msg = f"{job.image}: no {detector.category} found by {cfg.detector} (score >= {cfg.min_score:g})"
            log.warning("%s", msg)
            out.append({"image": str(job.image), "box": None, "error": msg})
        for d in found:
            out.append((replace(job, box=d.box), {"detector_score": d.score, "detector_label": d.label}))
    return out


def predict_detected(
    run: LoadedRun,
    detector: Detector,
    jobs: Sequence[PhotoJob],
    device: str | None = None,
    viz: str | Path | None = None,
    progress: bool = True,
) -> list[dict[str, Any]]:
    """The records of :func:`nvsm.predict.predict_jobs` for every object found (:func:`detect_jobs`),
    with the detector's score and class; photos without objects get an error record.

    Raises:
        ValueError: a job that has a box already (the detector finds the boxes), a bad device.
    """
    given = [j.where or str(j.image) for j in jobs if j.box is not None]
    if given:
        raise ValueError(f"{given[0]}: has a box; the detector finds the boxes (give boxes or --detect, not both)")
    plan = detect_jobs(detector, jobs, progress)
    todo = [p for p in plan if isinstance(p, tuple)]
    done = iter(predict_jobs(run, [j for j, _ in todo], device=device, viz=viz, progress=progress))
    records = []
    for p in plan:
        if isinstance(p, tuple):
            rec = next(done)
            rec.update(p[1])
            records.append(rec)
        else:
            records.append(p)
    return records
