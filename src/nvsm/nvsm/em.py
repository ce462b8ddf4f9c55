"""NVSM's EM-type training (paper 3.3): an optional warm-up on the labelled images, then rounds
that alternate the E-step (:class:`nvsm.nvsm.estep.EStep`: pseudo-label the whole unlabelled pool
with the current features) and the M-step (:func:`m_step`: train the feature extractor with NeMo's
contrastive loss, eqs. 4-5, on the labelled plus the pseudo-labelled images, updating the vertex
features by moving average, eq. 8), with a checkpoint after every round.

The M-step is one call, ``m_step(trainer, stage)``: a :class:`Stage` says what to train on (the
warm-up's labelled images, or a round's labelled plus pseudo-labelled ones, with their sampling
weights, seed and number of steps) and a :class:`Trainer` holds what trains (model, optimiser,
scaler, settings, the data-parallel backbone).

Under ``torchrun`` the E-step's steps run over the ranks (:mod:`nvsm.nvsm.ranks`) and the warm-up
and the rounds train through the data-parallel step of :mod:`nvsm.train` on the same global batches;
rank 0 alone writes the run folder. In one process every collective returns its input."""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import torch

from nvsm import dist
from nvsm.data.format import Annotation
from nvsm.data.images import PoseImages
from nvsm.devices import feature_autocast, peak_rss_mb
from nvsm.engine import Engine
from nvsm.evaluation import extract
from nvsm.model import PoseModel
from nvsm.nvsm.config import RESUME_FREE, NVSMConfig
from nvsm.nvsm.estep import Anchors, ERound, EStep, FeatureFn
from nvsm.nvsm.inputs import Inputs, load_inputs
from nvsm.nvsm.record import log_round, write_round
from nvsm.settings import defaults_of
from nvsm.train import build_optimizer, run_file_sections, train_pass
from nvsm.viz import plot_em

log = logging.getLogger(__package__)


@dataclass(frozen=True)
class Stage:
    """What one stage of an NVSM run trains on: ``steps`` batches of ``batch_size`` drawn with
    replacement from ``data`` (uniformly, or by ``weights (N,)`` double), with a generator seeded
    by ``seed`` (shared by the sampler and the training steps); ``desc`` names it on the progress bar."""

    data: torch.utils.data.Dataset
    steps: int
    batch_size: int
    seed: int
    desc: str
    weights: torch.Tensor | None = None


@dataclass
class Trainer:
    """What trains through a run: the model, its optimiser and AMP scaler (or ``None``), the
    training settings, the loss scale, the data-parallel backbone (``None`` in one process), the
    device and whether progress bars show."""

    model: PoseModel
    optimizer: torch.optim.Optimizer
    scaler: Any
    cfg: Any
    scale: float
    net: torch.nn.Module | None
    device: torch.device
    progress: bool


def m_step(trainer: Trainer, stage: Stage) -> dict[str, float]:
    """Train ``stage`` (:func:`nvsm.train.train_pass`); returns the mean of each statistic."""
    gen = torch.Generator().manual_seed(stage.seed)
    n = stage.steps * stage.batch_size
    if stage.weights is None:
        sampler = torch.utils.data.RandomSampler(stage.data, replacement=True, num_samples=n, generator=gen)
    else:
        sampler = torch.utils.data.WeightedRandomSampler(stage.weights, num_samples=n, replacement=True, generator=gen)
    loader = torch.utils.data.DataLoader(
        stage.data, batch_size=stage.batch_size, sampler=sampler, num_workers=trainer.cfg.num_workers, drop_last=True
    )
    t = trainer
    return train_pass(t.model, loader, t.cfg, t.scale, gen, t.optimizer, t.scaler, stage.desc, t.progress, net=t.net)


def warmup_stage(cfg, ncfg: NVSMConfig, inp: Inputs) -> Stage:
    """The warm-up: ``warmup_steps`` batches of the labelled images alone."""
    n = len(inp.anchors)
    data = PoseImages(inp.split, list(inp.anchors), flip=cfg.flip, seed=cfg.seed + 104729, cache=inp.cache)
    bs = min(cfg.batch_size, n) if n > 1 else 1
    return Stage(data, ncfg.warmup_steps, bs, cfg.seed + 104729, f"warm-up: training on the {n} labelled images")


def round_stage(cfg, ncfg: NVSMConfig, inp: Inputs, pseudo: list[Annotation], rnd: int) -> Stage:
    """Round ``rnd``'s (0-based) M-step: ``steps_per_round`` batches of the labelled plus the
    pseudo-labelled images, the labelled ones weighted up to ``anchor_fraction`` of the draws."""
    recs = list(inp.anchors) + pseudo
    data = PoseImages(inp.split, recs, flip=cfg.flip, seed=cfg.seed + 7919 * rnd, cache=inp.cache)
    n_a, n_p = len(inp.anchors), len(pseudo)
    w_a = max(1.0, ncfg.anchor_fraction * n_p / max(1e-9, (1 - ncfg.anchor_fraction) * n_a)) if n_p else 1.0
    weights = torch.tensor([w_a] * n_a + [1.0] * n_p, dtype=torch.double)
    bs = min(cfg.batch_size, len(recs)) if len(recs) > 1 else 1
    desc = f"round {rnd + 1}/{len(inp.ranges)}: training on {n_a} + {n_p}"
    return Stage(data, ncfg.steps_per_round, bs, cfg.seed + 1000 * (rnd + 1), desc, weights)


def feature_fn(trainer: Trainer, imagenet_strides: tuple[int, ...] | None) -> FeatureFn:
    """The E-step's features: the model's own, or (``imagenet_strides``) the trunk's ImageNet maps
    at those strides; computed on the trainer's device, returned on the CPU."""
    model, dev, cfg = trainer.model, trainer.device, trainer.cfg
    if imagenet_strides is None:
        fn = model.features
    else:
        fn = lambda x: model.backbone.pretrained_features(x, imagenet_strides)

    def features(data, flip=False, desc="features"):
        def run(x):
            with feature_autocast(dev, cfg.amp):
                return fn(x.to(dev))

        return extract(run, data, flip=flip, batch_size=cfg.batch_size, progress=trainer.progress, desc=desc)

    return features


def e_step(es: EStep, trainer: Trainer, rnd: int, half_range_deg: float) -> ERound:
    """Round ``rnd``'s (0-based) E-step with the model's current state: the first round matches with
    ImageNet features (``initial_features="imagenet"``) and mesh features from the anchors, later
    ones with the trained features and the learned vertex bank."""
    model, ncfg = trainer.model, es.ncfg
    model.eval()
    imagenet = rnd == 0 and ncfg.initial_features == "imagenet"
    features = feature_fn(trainer, ncfg.imagenet_strides if imagenet else None)
    bank = None if rnd == 0 else es.bank_features(model.memory)
    clutter = None if imagenet or int(model.clutter.filled) == 0 else model.clutter.mean()
    return es.run(rnd, half_range_deg, features, imagenet, bank=bank, clutter=clutter)


def start_training(eng: Engine, cfg, inp: Inputs, progress: bool) -> tuple[Trainer, int, bool]:
    """Seed, build the model and optimiser and let the engine restore them (and every generator)
    from the checkpoint: returns ``(trainer, rounds done, warmed up)``."""
    eng.seed(cfg.seed)  # the same on every rank: the model's initialisation and every draw are global
    model = PoseModel(inp.mcfg, pretrained=cfg.pretrained)
    opt, scaler = build_optimizer(model, cfg)
    start, _ = eng.setup(model, opt, scaler)  # the log is cut back to the checkpoint; the backbone wrapped
    ck = eng.checkpoint_in
    warmed = start > 0 or bool(ck is not None and ck.get("warmed_up", False))
    trainer = Trainer(model, opt, scaler, cfg, inp.mcfg.focal / 3000.0, eng.net, eng.device, progress)
    return trainer, start, warmed


def finish_round(eng: Engine, row: dict[str, Any], means: dict[str, float], tr: float) -> dict[str, Any]:
    """Complete round ``row`` with the M-step's statistics and times (its log row, whole)."""
    row.update({f"train_{k}": v for k, v in means.items()})
    row.update(
        {
            "round_seconds": round(time.perf_counter() - tr, 1),
            "seconds": round(eng.elapsed(), 1),
            "peak_rss_mb": peak_rss_mb(),
            **({"processes": dist.world_size()} if dist.world_size() > 1 else {}),  # resumable under another number
        }
    )
    return row


def run_em(eng: Engine, es: EStep, trainer: Trainer, inp: Inputs, start: int, rows: list) -> list[dict[str, Any]]:
    """Rounds ``start, ...`` of EM: E-step, its record, M-step, then the engine's end of a unit (log
    row, checkpoint after every round, the time budget: past ``max_minutes`` it stops, to resume).
    Returns every round's log row."""
    cfg, ncfg, n = trainer.cfg, es.ncfg, len(inp.ranges)
    for rnd in range(start, n):
        tr = time.perf_counter()
        rec = es.record(e_step(es, trainer, rnd, inp.ranges[rnd]), inp.pool)
        if eng.writes:
            write_round(eng.path, rec)
        log_round(rec, len(inp.anchors))
        means = m_step(trainer, round_stage(cfg, ncfg, inp, rec.pseudo, rnd))
        row = finish_round(eng, rec.row, means, tr)
        stop = eng.end_unit(rnd + 1, row, n)  # rank 0's clock decides for every rank
        rows.append(row)
        if eng.writes:
            title = f"NVSM {cfg.category}, {len(inp.anchors)} labels: pseudo-labels per round"
            plot_em(rows, eng.path / "em.png", title)
        if stop:
            break
    return rows


def save_model(eng: Engine, trainer: Trainer, ncfg: NVSMConfig, n_rounds: int, rows: list[dict[str, Any]]) -> None:
    """Write ``model.pt`` (rank 0), saying how many rounds are done and whether the run stopped early."""
    if not eng.writes:
        return
    done = bool(rows) and rows[-1]["round"] >= n_rounds
    info = {
        "train_config": asdict(trainer.cfg),
        "nvsm_config": asdict(ncfg),
        "rounds_done": rows[-1]["round"] if rows else 0,
        "rounds": n_rounds,
        "train_seconds": rows[-1]["seconds"] if rows else 0.0,
        "stopped_early": not done,
    }
    trainer.model.save(eng.path / "model.pt", "nvsm", info)


def _train_nvsm_in(eng: Engine, cfg, ncfg: NVSMConfig, unlabelled=None, unlabelled_split="train") -> Path:
    """:func:`train_nvsm` through the open engine ``eng``: inputs, resume, warm-up, EM rounds, model."""
    progress = eng.progress and dist.is_main()  # one set of progress bars: rank 0's
    inp = load_inputs(cfg, ncfg, eng.path, unlabelled, unlabelled_split)
    defaults = {"train": defaults_of(type(cfg)), "nvsm": defaults_of(NVSMConfig)}
    pool = {"unlabelled": None if unlabelled is None else str(unlabelled), "unlabelled_split": unlabelled_split}
    sections = run_file_sections(cfg, ncfg, pool)
    parts = ("train", "nvsm", "unlabelled")
    if not eng.begin(
        inp.resolved, parts, RESUME_FREE, len(inp.ranges), defaults, sections, inp.mcfg.to_dict(), cfg.seed
    ):
        return eng.path
    if eng.writes:  # rank 0 alone writes in the run folder
        (eng.path / "rounds").mkdir(parents=True, exist_ok=True)
        if inp.unreadable:
            (eng.path / "unreadable.txt").write_text("\n".join(inp.unreadable) + "\n")
    if dist.world_size() > 1:  # this rank's device (cuda:LOCAL_RANK); the recorded settings keep the one asked for
        cfg = replace(cfg, device=str(eng.device))
    trainer, start, warmed = start_training(eng, cfg, inp, progress)
    rows = eng.run.read_log()
    anchors = Anchors(PoseImages(inp.split, inp.anchors, cache=inp.cache), inp.poses, inp.principal, ncfg.flip_anchors)
    pool_data = PoseImages(inp.pool_split, inp.pool, cache=inp.cache, labelled=False)
    es = EStep.for_model(trainer.model, ncfg, eng.device, anchors=anchors, pool=pool_data)  # matching on the device
    if not warmed and ncfg.warmup_steps > 0:  # training on the labels alone (redone if a run stopped in it)
        means = m_step(trainer, warmup_stage(cfg, ncfg, inp))
        log.info(
            "warm-up: %d steps on the %d labelled images (loss %.3f, vertex accuracy %.2f)",
            ncfg.warmup_steps,
            len(inp.anchors),
            means["loss"],
            means["vertex_accuracy"],
        )
        eng.save(0, warmed_up=True)  # a run stopped in round 1 resumes after the warm-up
    rows = run_em(eng, es, trainer, inp, start, rows)
    save_model(eng, trainer, ncfg, len(inp.ranges), rows)
    return eng.path


def train_nvsm(
    cfg,
    ncfg: NVSMConfig | None = None,
    out: str | Path = "runs/nvsm",
    progress: bool = True,
    unlabelled: str | Path | None = None,
    unlabelled_split: str = "train",
) -> Path:
    """Train NVSM (section 3.3) into the run folder ``out``; resumes from its last finished round.

    Args:
        cfg: a :class:`nvsm.train.TrainConfig` (data, category, ``shots`` labelled images, optimiser,
            batch size, seed, device). Without ``unlabelled`` the rest of the category's training split
            is the unlabelled pool: its ground truth is never used for training, only to report
            pseudo-label accuracy. ``shots=None`` makes every record of the training split an anchor
            (needs ``unlabelled``).
        ncfg: the :class:`NVSMConfig`.
        unlabelled: another dataset whose ``<category>/<unlabelled_split>`` is the unlabelled pool
            (e.g. real photos from ``nvsm data photos``; records of any label kind). Its crops must
            have the labelled data's size and focal. Pseudo-label accuracy is reported only for
            pool records with a pose; for records with a coarse viewpoint the log gives, as a
            diagnostic never used for selection, the share of pseudo-labels in the labelled bin
            (``pseudo_coarse_acc_diagnostic``). If it names the labelled split itself, the anchors
            are left out of the pool (as without it).
        out: the run folder: ``config.json``, ``checkpoint.pt`` (after every round), ``model.pt``,
            ``em_log.jsonl`` (one line per round), ``em.png`` and ``rounds/round_XX.json`` (every
            pseudo-label with its score, and its error where ground truth exists).

    One process at a time trains in a folder (:func:`nvsm.io.run_lock`); a finished run asked for no
    more rounds than it has is left as it is. Under ``torchrun`` (``WORLD_SIZE`` > 1) it trains
    data-parallel (:mod:`nvsm.nvsm.ranks`, docs/distributed.md): ``cfg.batch_size`` is the global
    batch, rank 0 alone holds and writes ``out`` (``config.json`` records ``parallel``: the world
    size and the ranks' seeds; each log row its ``processes``), and the run resumes under any number
    of processes.

    Raises:
        ValueError: no ``shots``, too few labelled images, unreadable labelled images, an empty
            pool, a run folder holding a run with another configuration, or (under ``torchrun``)
            fewer than one labelled image per process or a ``batch_size`` below the number of processes.
        nvsm.io.FolderInUseError: another process trains in ``out``.
        nvsm.io.CheckpointError: ``out/checkpoint.pt`` is damaged or unsafe.
    """
    out = Path(out)
    if cfg.method != "nvsm":
        raise ValueError(f"method: train_nvsm() trains NVSM, but TrainConfig.method is {cfg.method!r}")
    opened = Engine.open(
        out,
        "nvsm train",
        log_name="em_log.jsonl",
        unit="round",
        device=cfg.device,
        progress=progress,
        max_minutes=cfg.max_minutes,
        checkpoint_seconds=0.0,  # after every round
        logger=log,
    )
    with opened as eng:
        return _train_nvsm_in(eng, cfg, ncfg or NVSMConfig(), unlabelled, unlabelled_split)
