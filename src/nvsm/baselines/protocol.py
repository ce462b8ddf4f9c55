"""The paper's pseudo-label protocol for the baselines (section 4.1).

Train a model on the labelled images, predict the unlabelled pool, keep the predictions whose
confidence passes ``tau`` (0.9), and train the final model from scratch on the labelled plus the
pseudo-labelled images. NVSM uses its own EM instead (:mod:`nvsm.nvsm`).

Confidences are calibrated as NVSM's match scores are (:func:`nvsm.pseudo.calibrate`): divided by the
95% quantile of the pool's confidences before ``tau`` applies, so one threshold means the same for
softmax products, NeMo's render-and-compare score (``1 - loss``, around 0.3-0.7) and NVSM's cosine
scores. With ``calibrated=False`` the raw confidence is thresholded (the paper's literal rule,
which for NeMo's score selects nothing).
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import torch

from nvsm.baselines.classification import PoseClassifier, predict_records, train_classifier
from nvsm.configs.nvsm import DEFAULT_TAU
from nvsm.data.format import Dataset
from nvsm.data.splits import select_records
from nvsm.evaluation import evaluate
from nvsm.io import write_json
from nvsm.model import PoseModel
from nvsm.pseudo import pseudo_record, pseudo_records, pseudo_stats, select_confident
from nvsm.train import train

log = logging.getLogger(__name__)

FINAL_PASSES = 8000
"""The default image passes of NeMo's final training under the pseudo-label protocol."""


def nemo_with_pseudo_labels(
    cfg,
    out: str | Path,
    tau: float = DEFAULT_TAU,
    calibrated: bool = True,
    final_passes: int = FINAL_PASSES,
    progress: bool = True,
) -> tuple[Path, dict[str, Any]]:
    """NeMo under the protocol: ``out/stage1`` (``cfg``: labelled only), then ``out`` (final model,
    trained for about ``final_passes`` image passes: NVSM's default budget is 5 rounds x 100 steps
    x 16). Returns the final run folder and the pseudo-label statistics (also ``out/pseudo.json``)."""
    out = Path(out)
    stats_path = out / "pseudo.json"
    split = Dataset(cfg.data).split(cfg.category, "train")
    labelled = select_records(split, cfg.shots, cfg.split_seed)
    ids = {r.id for r in labelled}
    pool = [r for r in split.records if r.id not in ids]
    if stats_path.exists():
        stats = json.loads(stats_path.read_text())
    else:
        s1 = train(cfg, out / "stage1", progress=progress)
        model, _ = PoseModel.load(s1 / "model.pt")
        res = evaluate(model, split, progress=progress, records=pool)
        poses = torch.tensor([p["pose"] if p["pose"] is not None else [math.nan] * 4 for p in res["predictions"]])
        conf = torch.tensor([p["confidence"] for p in res["predictions"]])
        keep = select_confident(conf, tau, calibrated)
        stats = {
            **pseudo_stats(pool, poses, keep),
            "tau": tau,
            "calibrated": calibrated,
            "pseudo_labels": [
                {"id": pool[i].id, "pose": poses[i].tolist()} for i in torch.nonzero(keep).flatten().tolist()
            ],
        }
        out.mkdir(parents=True, exist_ok=True)
        write_json(stats_path, stats, "pseudo-label statistics", indent=None)
    by_id = {r.id: r for r in pool}
    pseudo = [pseudo_record(by_id[p["id"]], p["pose"]) for p in stats["pseudo_labels"]]
    log.info(
        "NeMo pseudo-labels: %d of %d kept (%s within pi/6)", stats["n_pseudo"], len(pool), stats["pseudo_acc_pi_6"]
    )
    if not (out / "model.pt").exists():
        recs = list(labelled) + pseudo
        epochs = max(1, int(math.ceil(final_passes / len(recs)))) if pseudo else cfg.epochs
        train(replace(cfg, epochs=epochs), out, progress=progress, records=recs)
    return out, {k: v for k, v in stats.items() if k != "pseudo_labels"}


def classifier_with_pseudo_labels(
    ccfg,
    data: str | Path,
    categories: Sequence[str],
    shots: int,
    split_seed: int,
    out: str | Path,
    tau: float = DEFAULT_TAU,
    calibrated: bool = True,
    progress: bool = True,
):
    """A classification baseline under the protocol. One category: Spec; several: Gene (one model
    for all, pseudo-labels selected per category). Writes ``out/stage1`` and ``out`` (final) and
    ``out/pseudo.json``; returns ``(final model, {category: pseudo-label statistics})``."""
    out = Path(out)
    ds = Dataset(data)
    splits = {c: ds.split(c, "train") for c in categories}
    labelled = {c: select_records(splits[c], shots, split_seed) for c in categories}
    pools = {c: [r for r in splits[c].records if r.id not in {x.id for x in labelled[c]}] for c in categories}
    if (out / "classifier.pt").exists() and (out / "pseudo.json").exists():
        return PoseClassifier.load(out / "classifier.pt").to(ccfg.device), json.loads((out / "pseudo.json").read_text())
    stage1 = out / "stage1"
    model = (
        PoseClassifier.load(stage1 / "classifier.pt").to(ccfg.device)
        if (stage1 / "classifier.pt").exists()
        else train_classifier(
            ccfg, [(splits[c], r) for c in categories for r in labelled[c]], stage1, progress=progress
        )
    )
    items = [(splits[c], r) for c in categories for r in labelled[c]]
    stats = {}
    for c in categories:
        poses, conf = predict_records(model, splits[c], pools[c], progress=progress)
        keep = select_confident(conf, tau, calibrated)
        stats[c] = {**pseudo_stats(pools[c], poses, keep), "tau": tau, "calibrated": calibrated}
        items += [(splits[c], r) for r in pseudo_records(pools[c], poses, keep)]
        log.info(
            "%s pseudo-labels: %d of %d kept (%s within pi/6)",
            c,
            stats[c]["n_pseudo"],
            len(pools[c]),
            stats[c]["pseudo_acc_pi_6"],
        )
    final = train_classifier(ccfg, items, out, progress=progress)
    write_json(out / "pseudo.json", stats, "pseudo-label statistics", indent=None)
    return final, stats
