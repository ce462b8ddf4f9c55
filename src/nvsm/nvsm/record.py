"""The record of an E-step round: the ``em_log.jsonl`` row (before the M-step's statistics), the
``rounds/round_XX.json`` file (every pseudo-label with its score, and its error where ground truth
exists), the pseudo-labelled records the M-step trains on, and the round's log lines. Ground truth
of the pool is used here only to report; it never feeds the selection."""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from nvsm import dist
from nvsm.data.format import Annotation
from nvsm.geometry import pose_error
from nvsm.io import json_text
from nvsm.metrics import viewpoint_bin, viewpoint_index
from nvsm.pseudo import PseudoLabels, pseudo_record

if TYPE_CHECKING:
    from nvsm.nvsm.estep import ERound

log = logging.getLogger(__package__)


def warn_once(msg: str, *args: Any) -> None:
    """Log a warning about the run as a whole: on rank 0 (the other ranks of a data-parallel run
    compute the same and log it at debug level); in one process, :meth:`logging.Logger.warning`."""
    log.log(logging.WARNING if dist.is_main() else logging.DEBUG, msg, *args)


def pseudo_coarse_diagnostic(pool: Sequence[Annotation], pl: PseudoLabels) -> dict[str, Any]:
    """For pseudo-labelled pool records with a coarse viewpoint: how many (``pseudo_coarse_n``) and
    the share whose pseudo-label azimuth falls in the labelled 8-bin viewpoint
    (``pseudo_coarse_acc_diagnostic``, :mod:`nvsm.metrics`). A diagnostic for the log only: it is
    computed after the selection and never feeds it. ``{}`` when no pool record has a viewpoint."""
    if not any(r.label == "viewpoint" for r in pool):
        return {}
    idx = [k for k, i in enumerate(pl.index.tolist()) if pool[i].label == "viewpoint"]
    if not idx:
        return {"pseudo_coarse_n": 0, "pseudo_coarse_acc_diagnostic": None}
    bins = viewpoint_bin(pl.poses[idx, 0].double().numpy())
    want = np.array([viewpoint_index(pool[int(pl.index[k])].viewpoint) for k in idx])
    return {"pseudo_coarse_n": len(idx), "pseudo_coarse_acc_diagnostic": float((bins == want).mean())}


@dataclass
class RoundRecord:
    """``row``: the round's ``em_log.jsonl`` row so far; ``file``: ``rounds/round_XX.json``;
    ``pseudo``: the pseudo-labelled records (the pool records with their pseudo-label's pose)."""

    row: dict[str, Any]
    file: dict[str, Any]
    pseudo: list[Annotation]


def pool_truth(pool: Sequence[Annotation]) -> tuple[torch.Tensor, torch.Tensor]:
    """``(poses (M, 4) float64, has (M,) bool)``: the pool's ground truth, NaN where a record has none."""
    gt = torch.tensor([r.pose if r.has_pose else [math.nan] * 4 for r in pool], dtype=torch.float64)
    return gt, torch.tensor([r.has_pose for r in pool])


def round_row(er: ERound, pool: Sequence[Annotation], warmup_steps: int) -> tuple[dict[str, Any], torch.Tensor]:
    """The round's log row and ``err (N,)``, each pseudo-label's pose error (NaN without ground truth)."""
    pl = er.labels
    gt, has_gt = pool_truth(pool)
    err = pose_error(pl.poses.double(), gt[pl.index]) if len(pl) else torch.zeros(0)  # NaN without ground truth
    all_err = pose_error(er.views[er.scores.argmax(0)].double(), gt)
    known = has_gt[pl.index] if len(pl) else torch.zeros(0, dtype=torch.bool)
    row: dict[str, Any] = {
        "round": er.round,
        "range_deg": er.range_deg,
        "features": er.features,
        "warmup_steps": warmup_steps,
        "views": int(er.views.shape[0]),
        "vertices_seen": int((er.seen > 0).sum()),
        "reference_score": er.reference,
        "tau": pl.tau,
        "tau_lowered": pl.lowered,
        "pool": len(pool),
        "n_pseudo": len(pl),
        "pseudo_acc_pi_6": float((err[known] < math.pi / 6).double().mean()) if known.any() else None,
        "pseudo_median_error_deg": math.degrees(float(err[known].median())) if known.any() else None,
        "best_match_acc_pi_6_all": float((all_err[has_gt] < math.pi / 6).double().mean()) if has_gt.any() else None,
        **pseudo_coarse_diagnostic(pool, pl),
    }
    return row, err


def round_record(er: ERound, pool: Sequence[Annotation], warmup_steps: int) -> RoundRecord:
    """The record of round ``er`` over the pool's records ``pool``; ``warmup_steps``: the warm-up
    before it (0 after round 1)."""
    row, err = round_row(er, pool, warmup_steps)
    pl, index = er.labels, er.labels.index.tolist()
    pseudo = [
        pseudo_record(pool[i], pl.poses[k].tolist(), {"round": er.round, "score": float(pl.score[k])})
        for k, i in enumerate(index)
    ]
    file = {
        "round": er.round,
        **{k: row[k] for k in ("range_deg", "features", "tau", "reference_score")},
        "pseudo_labels": [
            {
                "id": pool[i].id,
                "pose": pl.poses[k].tolist(),
                "score": float(pl.score[k]),
                "error_deg": math.degrees(float(err[k])) if pool[i].has_pose else None,
            }
            for k, i in enumerate(index)
        ],
    }
    return RoundRecord(row, file, pseudo)


def write_round(out: Path, rec: RoundRecord) -> Path:
    """Write ``rec.file`` as ``out/rounds/round_XX.json``."""
    path = out / "rounds" / f"round_{rec.row['round']:02d}.json"
    path.write_text(json_text(rec.file) + "\n")
    return path


def log_round(rec: RoundRecord, n_labelled: int) -> None:
    """The round's log lines: a warning when nothing was pseudo-labelled, then the summary."""
    row = rec.row
    if not rec.pseudo:
        warn_once(
            "round %d: no unlabelled image passed the threshold (tau down to %.2f); training on the %d labelled "
            "images only",
            row["round"],
            row["tau"],
            n_labelled,
        )
    log.info(
        "round %d (range %.0f deg, %s features): %d of %d unlabelled images pseudo-labelled, tau %.2f%s%s",
        row["round"],
        row["range_deg"],
        row["features"],
        row["n_pseudo"],
        row["pool"],
        row["tau"],
        f", {100 * row['pseudo_acc_pi_6']:.1f}% within pi/6, median {row['pseudo_median_error_deg']:.1f} deg"
        if row["pseudo_acc_pi_6"] is not None
        else "",
        f"; diagnostic only: {100 * row['pseudo_coarse_acc_diagnostic']:.1f}% of {row['pseudo_coarse_n']} "
        "in their coarse viewpoint bin"
        if row.get("pseudo_coarse_acc_diagnostic") is not None
        else "",
    )
