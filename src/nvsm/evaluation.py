"""Evaluation of a pose model on a dataset split, and the feature extraction it runs on.

:func:`evaluate` estimates every labelled record's pose (the backbone's features, then
render-and-compare, :class:`nvsm.pose.PoseEstimator`) and returns the metrics by label kind with
timings and per-image predictions (the dict ``nvsm eval`` writes); :func:`metrics_markdown` is its
table. :func:`extract` / :func:`extract_features` compute a split's feature maps (also NVSM's
matching and the analyses use them); :func:`check_crops` checks that records have a model's crop
scale.
"""

from __future__ import annotations

import logging
import math
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import asdict
from typing import Any

import torch
from tqdm import tqdm

from nvsm.data.format import Annotation, DatasetError, Split
from nvsm.data.images import PoseImages
from nvsm.devices import feature_autocast, peak_rss_mb
from nvsm.frontback import annotate_predictions
from nvsm.geometry import pose_error, pose_metrics
from nvsm.metrics import VIEWPOINTS, coarse_markdown, coarse_viewpoint_metrics, viewpoint_bin
from nvsm.model import ModelConfig, PoseModel
from nvsm.pose import PoseConfig, PoseEstimator

log = logging.getLogger(__name__)

__all__ = ["COARSE_TITLE", "check_crops", "evaluate", "extract", "extract_features", "metrics_markdown"]


def check_crops(mcfg: ModelConfig, split: Split, records: Sequence[Annotation], what: str) -> None:
    """Check that the records' crops have the model's crop size and focal (the same crop scale).

    Raises:
        ValueError: naming the split, ``what`` it is, both sizes and the fix.
    """
    h, w = mcfg.crop_size
    bad = [r for r in records if (r.height, r.width) != (h, w) or abs(r.focal - mcfg.focal) > 1e-6 * mcfg.focal]
    if bad:
        r = bad[0]
        raise ValueError(
            f"{split.root}: the {what}'s crops are {r.height}x{r.width} with focal {r.focal:g} ({len(bad)} of "
            f"{len(records)} records, e.g. {r.id}); the model's are {h}x{w} with focal {mcfg.focal:g}: "
            f"convert the data at crop scale {mcfg.focal / 3000.0:g} (--scale)"
        )


@torch.no_grad()
def extract(
    fn,
    images: torch.utils.data.Dataset,
    flip: bool = False,
    batch_size: int = 16,
    progress: bool = False,
    desc: str = "features",
) -> torch.Tensor:
    """``(N, C, h, w)`` features ``fn(batch)`` of a dataset's images (items ``(image, ...)``,
    optionally mirrored), as float32 on the CPU."""
    out = []
    for s in tqdm(range(0, len(images), batch_size), desc=desc, disable=not progress, leave=False):
        x = torch.stack([images[i][0] for i in range(s, min(s + batch_size, len(images)))])
        if flip:
            x = x.flip(-1)
        out.append(fn(x).float().cpu())  # cpu: stored (a whole split's maps); batches go back to the device
    return torch.cat(out) if out else torch.zeros(0)


def extract_features(
    model: PoseModel,
    split: Split,
    records: Sequence[Annotation],
    device: str = "cpu",
    batch_size: int = 16,
    progress: bool = True,
    unreadable: dict[str, str] | None = None,
    flip: bool = False,
    amp: bool = True,
) -> torch.Tensor:
    """``(N, D, h, w)`` float32 feature maps of the records' crops (eval mode; with ``flip``, of the
    crops mirrored horizontally), computed on ``device`` (the model is moved there; with ``amp`` on
    CUDA the backbone runs under float16 autocast, :func:`nvsm.devices.feature_autocast`) and kept on
    the CPU (they are many: the pose loop moves each batch back to the estimator's device). With
    ``unreadable`` (a dict), images that cannot be read are listed there instead of raising (see
    :class:`PoseImages`)."""
    model.eval().to(device)
    data = PoseImages(split, records, labelled=False, unreadable=unreadable)

    def fn(x: torch.Tensor) -> torch.Tensor:
        with feature_autocast(device, amp):
            return model.features(x.to(device))

    desc = "mirrored" if flip else "features"
    return extract(fn, data, flip=flip, batch_size=batch_size, progress=progress, desc=desc)


def evaluate(
    model: PoseModel,
    split: Split,
    pose_config: PoseConfig | None = None,
    device: str = "cpu",
    progress: bool = True,
    records: Sequence[Annotation] | None = None,
    amp: bool = True,
) -> dict[str, Any]:
    """Estimate every labelled record's pose; return metrics by label kind, with timings.

    Everything runs on ``device`` (the model is moved there): the backbone (under float16 autocast
    on CUDA with ``amp``; ignored on the CPU), then the render-and-compare estimator
    (:meth:`nvsm.model.PoseModel.estimator`: scoring and refinement in float32, ``backend="auto"``
    rasterising with ``torch`` on CUDA). Feature maps wait on the CPU between the two stages and
    each batch's results come back to the CPU for the report. ``seconds_per_image`` times the two
    stages (synchronised on CUDA); ``device`` and ``amp`` (whether autocast was used) are recorded.

    Records with a full pose (format label ``"pose"``) give today's metrics: ``overall``,
    ``by_occlusion`` (with the share of misses that are front/back flips) and ``by_instance``.
    Records with only a coarse viewpoint (label ``"viewpoint"``) give ``coarse_viewpoint``, the 8-bin
    accuracy of the predicted azimuth per view with its confusion matrix
    (:func:`nvsm.metrics.coarse_viewpoint_metrics`). Records without a label are skipped and counted
    in ``skipped_unlabelled``; ``labels`` counts the records of each kind evaluated.
    Images whose pose estimation fails are reported in ``failed`` and counted with error pi/2 (a
    wrong bin for coarse records); so are images that cannot be read (missing, truncated, or of
    another size than their record says), which are also listed with their message in ``unreadable``.
    Each record's row in ``predictions`` holds its ``pose`` ``[azimuth, elevation, theta, distance]``
    (radians), or ``None`` where none was estimated (an unreadable image, a failed estimation).

    Raises:
        DatasetError: no records to evaluate (an empty split).
        ValueError: no record carries a pose or a viewpoint (an unlabelled pool cannot be evaluated).
    """
    recs, skipped = _labelled_records(split, records)
    check_crops(model.config, split, recs, "evaluation data")
    pc = pose_config or PoseConfig()
    t0 = time.perf_counter()
    unreadable: dict[str, str] = {}
    dev = torch.device(device)
    feats = extract_features(model, split, recs, device, progress=progress, unreadable=unreadable, amp=amp)
    mirrored = None
    if pc.flip_test:  # test-time mirroring (PoseConfig.flip_test); unreadable images are listed by the first pass
        mirrored = extract_features(model, split, recs, device, progress=progress, unreadable={}, flip=True, amp=amp)
    t_feat = time.perf_counter() - t0
    est = model.estimator(pc)  # on the model's device: extract_features moved it to `device`
    t1 = time.perf_counter()
    preds, confs, failed, fb = _estimate(est, feats, mirrored, recs, pc.batch_size, progress)
    t_pose = time.perf_counter() - t1
    pred = torch.cat(preds)
    conf = torch.cat(confs)
    if unreadable:  # no pose for an image that was never seen
        bad = torch.tensor([r.id in unreadable for r in recs])
        pred[bad] = float("nan")
        conf[bad] = 0.0
        failed = sorted(set(failed) | set(unreadable))
    n = len(recs)
    out, err, pred_bin = _label_metrics(recs, pred)
    predictions = _prediction_rows(recs, pred, conf, err, pred_bin)
    if fb:  # the front/back decision (nvsm.frontback): what it changed, in the rows and summed
        out["frontback"] = _frontback_report(recs, predictions, pred, fb)
    return {
        **out,
        "labels": dict(sorted(Counter(r.label for r in recs).items())),
        "skipped_unlabelled": skipped,
        "n_images": n,
        "failed": failed,
        "unreadable": dict(sorted(unreadable.items())),
        "seconds_per_image": {"features": t_feat / n, "pose": t_pose / n},
        "device": str(dev),
        "amp": bool(amp and dev.type == "cuda"),
        "peak_rss_mb": peak_rss_mb(),
        "pose_config": asdict(pc),
        "predictions": predictions,
    }


def _labelled_records(split: Split, records: Sequence[Annotation] | None) -> tuple[list[Annotation], int]:
    """The records of ``records`` (default: all of ``split``'s) that carry a label, and how many were
    left out (label ``"none"``, logged).

    Raises:
        DatasetError: no records at all.
        ValueError: none carries a pose or a viewpoint.
    """
    recs_all = list(records) if records is not None else list(split.records)
    if not recs_all:
        raise DatasetError(f"{split.root}: split {split.category}/{split.name} has no images to evaluate")
    recs = [r for r in recs_all if r.label != "none"]
    skipped = len(recs_all) - len(recs)
    if not recs:
        raise ValueError(
            f"{split.root}: none of its {len(recs_all)} records carries a pose or a viewpoint (label 'none'): "
            "an unlabelled split cannot be evaluated; evaluate a split with labels"
        )
    if skipped:
        log.warning("%s: %d of %d records carry no label and are skipped", split.root, skipped, len(recs_all))
    return recs, skipped


def _label_metrics(
    recs: Sequence[Annotation], pred: torch.Tensor
) -> tuple[dict[str, Any], torch.Tensor, dict[int, str]]:
    """The metrics of the predicted poses ``pred (N, 4)`` by label kind (records with a pose:
    :func:`_pose_report`; with a coarse viewpoint: ``coarse_viewpoint``), each record's error
    ``(N,)`` radians (NaN without a pose) and the predicted 8-bin view of the coarse records."""
    n = len(recs)
    is_pose = [r.has_pose for r in recs]
    err = torch.full((n,), float("nan"), dtype=torch.float64)
    out: dict[str, Any] = {}
    if any(is_pose):
        ip = torch.tensor(is_pose)
        prec = [r for r in recs if r.has_pose]
        err[ip] = pose_error(pred[ip], torch.tensor([r.pose for r in prec]))
        out.update(_pose_report(prec, pred[ip], err[ip]))
    vp_idx = [i for i, r in enumerate(recs) if r.label == "viewpoint"]
    pred_bin: dict[int, str] = {}
    if vp_idx:
        az = pred[vp_idx, 0].double().numpy()
        out["coarse_viewpoint"] = coarse_viewpoint_metrics(az, [recs[i].viewpoint for i in vp_idx])
        pred_bin = {i: VIEWPOINTS[int(viewpoint_bin(a))] for i, a in zip(vp_idx, az) if math.isfinite(a)}
    return out, err, pred_bin


def _frontback_report(
    recs: Sequence[Annotation],
    predictions: list[dict[str, Any]],
    pred: torch.Tensor,
    fb: Sequence[tuple[int, torch.Tensor, torch.Tensor]],
) -> dict[str, Any]:
    """:func:`nvsm.frontback.annotate_predictions` of the batches' decisions ``fb`` (``(start,
    poses before (b, 4), turned (b,))``) over the final poses ``pred (N, 4)``."""
    before, turned = pred.clone(), torch.zeros(len(recs), dtype=torch.long)
    for s, b, t in fb:
        before[s : s + len(t)], turned[s : s + len(t)] = b, t
    return annotate_predictions(predictions, [r.pose if r.has_pose else None for r in recs], before, turned)


def _estimate(
    est: PoseEstimator,
    feats: torch.Tensor,
    mirrored: torch.Tensor | None,
    recs: Sequence[Annotation],
    batch_size: int,
    progress: bool,
) -> tuple[list[torch.Tensor], list[torch.Tensor], list[str], list[tuple[int, torch.Tensor, torch.Tensor]]]:
    """Render-and-compare of the feature maps ``feats (N, D, h, w)`` (and ``mirrored``) batch by
    batch; a failing batch is retried image by image (an image that fails gets a NaN pose). Returns
    the poses ``(b, 4)`` and confidences ``(b,)`` per batch, the failed records' ids and the
    front/back decision per batch ``(start, poses before, turned)`` (on the CPU)."""
    preds, confs, failed, fb = [], [], [], []
    for s in tqdm(range(0, len(recs), batch_size), desc="pose", disable=not progress, leave=False):
        fm = feats[s : s + batch_size].to(est.device)
        fmm = None if mirrored is None else mirrored[s : s + batch_size].to(est.device)
        try:
            res = est(fm, fmm)
            preds.append(res.poses.cpu())  # cpu: the report
            confs.append(res.confidence.cpu())  # cpu: the report
            if res.turned is not None:  # the front/back decision (nvsm.frontback): what it changed
                fb.append((s, res.before.cpu(), res.turned.cpu()))  # cpu: the report
            failed += [recs[s + i].id for i in torch.nonzero(res.failed).flatten().tolist()]
        except Exception as exc:  # a batch never lost: fall back to one image at a time
            log.warning("pose batch at %d failed (%s); retrying image by image", s, exc)
            for i in range(fm.shape[0]):
                try:
                    r1 = est(fm[i : i + 1], None if fmm is None else fmm[i : i + 1])
                    preds.append(r1.poses.cpu())  # cpu: the report
                    confs.append(r1.confidence.cpu())  # cpu: the report
                except Exception as exc1:
                    log.error("pose estimation failed for %s: %s", recs[s + i].id, exc1)
                    failed.append(recs[s + i].id)
                    preds.append(torch.full((1, 4), float("nan")))
                    confs.append(torch.zeros(1))
    return preds, confs, failed, fb


def _prediction_rows(
    recs: Sequence[Annotation], pred: torch.Tensor, conf: torch.Tensor, err: torch.Tensor, pred_bin: dict[int, str]
) -> list[dict[str, Any]]:
    """:func:`evaluate`'s ``predictions``: one row per record (``pred (N, 4)``, ``conf (N,)``,
    ``err (N,)`` radians, NaN without a pose; ``pred_bin``: the predicted 8-bin view of coarse records)."""
    predictions = []
    for i, r in enumerate(recs):
        pose = pred[i].tolist() if bool(torch.isfinite(pred[i]).all()) else None  # no pose: written as null
        row = {
            "id": r.id,
            "pose": pose,
            "confidence": float(conf[i]),
            "occlusion_level": r.occlusion_level,
            "label": r.label,
            "error_deg": _error_deg(err[i]) if r.has_pose else None,
        }
        if r.label == "viewpoint":
            row.update({"viewpoint": r.viewpoint, "predicted_viewpoint": pred_bin.get(i)})
        predictions.append(row)
    return predictions


def _error_deg(err: torch.Tensor) -> float:
    """A prediction's error in degrees for the JSON; a failed one (NaN) counts as pi/2, as in the metrics."""
    e = float(err)
    return math.degrees(e) if math.isfinite(e) else 90.0


def _pose_report(recs: Sequence[Annotation], pred: torch.Tensor, err: torch.Tensor) -> dict[str, Any]:
    """The pose metrics of :func:`evaluate` over records with a full pose (``pred (N, 4)``, ``err (N,)`` radians)."""
    gt = torch.tensor([r.pose for r in recs])
    levels = sorted({r.occlusion_level for r in recs})
    # misses (error > pi/6) whose azimuth is off by more than 150 degrees: front/back confusions
    daz = torch.remainder(pred[:, 0].double() - gt[:, 0].double() + math.pi, 2 * math.pi) - math.pi
    flip = (daz.abs() > math.radians(150)) & (err > math.pi / 6)
    level_mask = {lv: torch.tensor([r.occlusion_level == lv for r in recs]) for lv in levels}
    by_level = {}
    for lv, m in level_mask.items():
        miss = (err[m] > math.pi / 6).sum().item()
        by_level[f"L{lv}"] = {
            **pose_metrics(err[m]).to_dict(),
            "misses_front_back": (flip[m].sum().item() / miss) if miss else 0.0,
        }
    by_instance = {}
    for inst in sorted({r.instance for r in recs}):
        m = torch.tensor([r.instance == inst for r in recs])
        by_instance[inst] = {f"L{lv}": pose_metrics(err[m & lm]).to_dict() for lv, lm in level_mask.items()}
    return {"overall": pose_metrics(err).to_dict(), "by_occlusion": by_level, "by_instance": by_instance}


COARSE_TITLE = "8-bin viewpoint accuracy of the predicted azimuth (coarse labels):"


def metrics_markdown(result: dict[str, Any], title: str = "") -> str:
    """A markdown table: Acc@pi/6, Acc@pi/18, median error per occlusion level and overall (records
    with a pose), then the coarse viewpoint report (records with a coarse viewpoint) if any."""
    lines = [title] if title else []
    if result.get("skipped_unlabelled"):
        lines += [f"({result['skipped_unlabelled']} records without a label skipped.)", ""]
    if "overall" not in result:
        if "coarse_viewpoint" in result:
            lines.append(coarse_markdown(result["coarse_viewpoint"], COARSE_TITLE))
        return "\n".join(lines) + "\n"
    cols = list(result["by_occlusion"].items()) + [("all", result["overall"])]
    lines += ["| metric | " + " | ".join(k for k, _ in cols) + " |", "|---|" + "---|" * len(cols)]
    lines.append("| Acc@pi/6 (%) | " + " | ".join(f"{100 * m['acc_pi_6']:.1f}" for _, m in cols) + " |")
    lines.append("| Acc@pi/18 (%) | " + " | ".join(f"{100 * m['acc_pi_18']:.1f}" for _, m in cols) + " |")
    lines.append("| median error (deg) | " + " | ".join(f"{m['median_error_deg']:.1f}" for _, m in cols) + " |")
    lines.append("| images | " + " | ".join(str(m["n"]) for _, m in cols) + " |")
    if all("misses_front_back" in m for _, m in cols[:-1]):
        lines.append(
            "| misses that are front/back flips (%) | "
            + " | ".join(f"{100 * m['misses_front_back']:.0f}" for _, m in cols[:-1])
            + " | |"
        )
    if result.get("by_instance"):
        lv0 = next(iter(result["by_occlusion"]))
        lines.append("")
        lines.append(
            f"Acc@pi/6 at {lv0} per instance: "
            + ", ".join(
                f"{k} {100 * v[lv0]['acc_pi_6']:.0f}% ({v[lv0]['n']})"
                for k, v in result["by_instance"].items()
                if v[lv0]["n"]
            )
        )
    if "coarse_viewpoint" in result:
        lines += ["", coarse_markdown(result["coarse_viewpoint"], COARSE_TITLE)]
    return "\n".join(lines) + "\n"
