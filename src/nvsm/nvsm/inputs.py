"""An NVSM run's inputs: the labelled images (anchors), the unlabelled pool, their readable crops,
the labelled views and the round schedule, checked before any training; and the settings they
resolve to (``config.json``)."""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from nvsm import dist
from nvsm.data.format import Annotation, Dataset, Split
from nvsm.data.images import cache_key
from nvsm.data.splits import select_records
from nvsm.evaluation import check_crops
from nvsm.model import ModelConfig
from nvsm.nvsm.anchors import anchor_views, max_spread_deg
from nvsm.nvsm.config import NVSMConfig
from nvsm.nvsm.record import warn_once
from nvsm.nvsm.synthesis import coverage_range_deg, range_schedule
from nvsm.train import model_config_for

log = logging.getLogger(__package__)


def readable(
    split: Split, records: Sequence[Annotation], cache: dict[tuple[str, str], np.ndarray]
) -> tuple[list[Annotation], list[str]]:
    """Decode every record's crop into ``cache``; return the readable records and a message per
    unreadable one."""
    ok, bad = [], []
    for r in records:
        if cache_key(split, r) in cache:
            ok.append(r)
            continue
        try:
            cache[cache_key(split, r)] = np.array(split.load_image(r), dtype=np.uint8)
            ok.append(r)
        except Exception as exc:  # DatasetError, truncated files, ...
            bad.append(f"{r.id}: {exc}")
    return ok, bad


def unlabelled_pool(
    cfg, split: Split, anchors: Sequence[Annotation], unlabelled: str | Path | None, unlabelled_split: str = "train"
) -> tuple[Split, list[Annotation], dict[str, Any]]:
    """The unlabelled pool of an NVSM run: ``(its split, its records, its settings for config.json)``.

    Without ``unlabelled``: the training split less the anchors. With it: the records of
    ``<unlabelled>/<category>/<unlabelled_split>`` (less the anchors if that is the labelled split).

    Raises:
        ValueError: the pool dataset lacks the category or split, its record ids collide with the
            anchors', or the pool is empty.
        nvsm.data.format.DatasetError: the pool dataset cannot be read.
    """
    aid = {r.id for r in anchors}
    if unlabelled is None:
        return split, [r for r in split.records if r.id not in aid], {}
    uds = Dataset(unlabelled)
    if cfg.category not in uds.categories:
        raise ValueError(f"--unlabelled: {unlabelled} has no category {cfg.category!r} (it has {uds.categories})")
    if unlabelled_split not in uds.splits(cfg.category):
        raise ValueError(
            f"--unlabelled-split: {unlabelled} has no split {cfg.category}/{unlabelled_split!r} "
            f"(it has {uds.splits(cfg.category)})"
        )
    psplit = uds.split(cfg.category, unlabelled_split)
    if psplit.root.resolve() == split.root.resolve():
        recs = [r for r in psplit.records if r.id not in aid]
    else:
        clash = sorted(aid & {r.id for r in psplit.records})
        if clash:
            raise ValueError(
                f"--unlabelled: {len(clash)} record ids of {psplit.root} are also labelled ids of "
                f"{split.root} (e.g. {clash[0]}); give the pool unique ids"
            )
        recs = list(psplit.records)
    if not recs:
        raise ValueError(f"--unlabelled: {psplit.root} holds no unlabelled record")
    kinds = dict(sorted(Counter(r.label for r in recs).items()))
    log.info(
        "unlabelled pool: %d records of %s (%s)",
        len(recs),
        psplit.root,
        ", ".join(f"{k} {v}" for k, v in kinds.items()),
    )
    return psplit, recs, {"data": str(unlabelled), "split": unlabelled_split, "labels": kinds}


@dataclass
class Inputs:
    """What an NVSM run trains on: the labelled ``split`` and its readable ``anchors``, the pool's
    split and readable records (``unreadable``: a message per left-out image), the decoded crops
    (``cache``), the model's settings, the labelled views ``poses (A', 4)`` / ``principal (A', 2)``
    (:func:`~nvsm.nvsm.anchors.anchor_views`), the coverage half-range, every round's half-range
    and the resolved settings for ``config.json``."""

    split: Split
    anchors: list[Annotation]
    pool_split: Split
    pool: list[Annotation]
    unreadable: list[str]
    cache: dict[tuple[str, str], np.ndarray]
    mcfg: ModelConfig
    poses: torch.Tensor
    principal: torch.Tensor
    cover: float
    ranges: list[float]
    resolved: dict[str, Any]


def labelled_split(cfg, unlabelled) -> tuple[Dataset, Split]:
    """The dataset and training split of the labelled images, checked against ``cfg.shots``."""
    ds = Dataset(cfg.data)
    if cfg.category not in ds.categories:
        raise ValueError(f"category: {cfg.category!r} is not in {cfg.data} (it has {ds.categories})")
    if cfg.shots is None and unlabelled is None:
        raise ValueError(
            "NVSM needs --shots: the number of labelled images (the rest of the split is the "
            "unlabelled pool), or --shots all with an --unlabelled pool"
        )
    split = ds.split(cfg.category, "train", nonempty=True)
    if unlabelled is None and cfg.shots >= len(split.records):
        raise ValueError(
            f"shots: {cfg.shots} labelled images leave no unlabelled pool in {cfg.category}/train "
            f"({len(split.records)} images)"
        )
    return ds, split


def load_anchors(cfg, split: Split, cache: dict) -> list[Annotation]:
    """The readable labelled images (``cfg.shots`` of ``split`` with ``cfg.split_seed``).

    Raises:
        ValueError: one cannot be read, or too few for the processes' batches.
    """
    world = dist.world_size()
    anchors, bad = readable(split, select_records(split, cfg.shots, cfg.split_seed), cache)
    if bad:
        raise ValueError(f"{len(bad)} labelled image(s) cannot be read, e.g. {bad[0]}; fix or remove them")
    if min(cfg.batch_size, len(anchors)) < world:  # a round may train on the labelled images alone
        raise ValueError(
            f"batch_size: NVSM over {world} processes needs global batches of at least {world} images, and a round "
            f"may train on the {len(anchors)} labelled image(s) alone (batch {min(cfg.batch_size, len(anchors))}): "
            "launch fewer processes (torchrun --nproc-per-node), label more images or raise --batch-size"
        )
    return anchors


def schedule(ncfg: NVSMConfig, n_anchors: int, poses: torch.Tensor) -> tuple[float, list[float]]:
    """``(coverage half-range, every round's half-range)`` for the labelled views ``poses``, with a
    warning when the labelled poses are all alike or the rounds do not reach the whole circle."""
    spread = max_spread_deg(poses[:n_anchors])
    cover = coverage_range_deg(poses[:, 0])
    ranges = range_schedule(ncfg, cover)
    if n_anchors > 1 and spread < 20.0:
        warn_once(
            "the %d labelled poses are all alike (at most %.0f degrees apart): matching must reach %.0f degrees "
            "from them; "
            "the schedule has %d rounds (%s degrees). Label more varied poses if you can.",
            n_anchors,
            spread,
            cover,
            len(ranges),
            ranges,
        )
    if ranges[-1] < 180.0:
        warn_once(
            "with %d rounds the synthesis range reaches %.0f degrees only; %.0f are needed to cover the pose space",
            len(ranges),
            ranges[-1],
            cover,
        )
    return cover, ranges


def load_inputs(cfg, ncfg: NVSMConfig, out: Path, unlabelled=None, unlabelled_split: str = "train") -> Inputs:
    """Every input of an NVSM run into the folder ``out``, checked (:func:`nvsm.nvsm.em.train_nvsm`
    documents the errors)."""
    ds, split = labelled_split(cfg, unlabelled)
    cache: dict[tuple[str, str], np.ndarray] = {}
    anchors = load_anchors(cfg, split, cache)
    mcfg = model_config_for(cfg, ds, split)
    pool_split, pool, pool_settings = unlabelled_pool(cfg, split, anchors, unlabelled, unlabelled_split)
    check_crops(mcfg, pool_split, pool, "unlabelled pool")
    pool, bad = readable(pool_split, pool, cache)
    if bad:
        warn_once(
            "%d unlabelled image(s) cannot be read and are left out (listed in %s), e.g. %s",
            len(bad),
            out / "unreadable.txt",
            bad[0],
        )
    if not pool:
        raise ValueError(f"{pool_split.root}: no readable unlabelled images")
    poses, principal = anchor_views(anchors, ncfg.flip_anchors)
    cover, ranges = schedule(ncfg, len(anchors), poses)
    resolved = {
        "train": asdict(cfg),
        "nvsm": asdict(ncfg),
        "anchors": sorted({r.id for r in anchors}),
        "n_labelled": len(anchors),
        "pool_size": len(pool),
        "unreadable": len(bad),
        "coverage_range_deg": cover,
        "ranges_deg": ranges,
        "unlabelled": pool_settings,  # {} : the rest of the training split
    }
    return Inputs(split, anchors, pool_split, pool, bad, cache, mcfg, poses, principal, cover, ranges, resolved)
