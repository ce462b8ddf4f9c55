"""Contrastive training of the pose model on labelled images (NeMo), through the engine
(:mod:`nvsm.engine`); the evaluation is in :mod:`nvsm.evaluation`.

One training step (NeMo's recipe, paper eqs. 4-5):

1. extract unit features ``F = Psi(I)`` at stride 8;
2. project the cuboid's vertices with each image's pose and crop camera, find the visible ones
   (z-buffer at crop resolution) and sample ``F`` bilinearly at their projections;
3. sample background features at random cells outside the rendered cuboid;
4. the contrastive loss against the vertex bank and the clutter bank (:mod:`nvsm.losses`);
5. a gradient step on the backbone, then the moving-average update of the vertex bank and a push of
   the background features into the clutter bank.

Images are flipped horizontally with probability 0.5, with the pose ``(2 pi - a, e, -theta)`` and the
principal point mirrored. Every run folder holds ``config.json`` (the resolved configuration) and
``config.yaml`` (the run file: ``nvsm train --config`` reruns it), both written before the first
epoch, ``checkpoint.pt`` (the latest epoch, with the optimiser and every generator's state, for
resuming), ``model.pt`` (the final model), ``log.jsonl`` (one line of statistics per epoch) and the
evaluations' JSON and markdown.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import torch
from tqdm import tqdm

from nvsm import dist
from nvsm.configs.train import TrainConfig
from nvsm.data.format import Annotation, Dataset, Split
from nvsm.data.images import PoseImages
from nvsm.data.shapes import mesh_radial_for
from nvsm.data.splits import select_records
from nvsm.devices import check_device, peak_rss_mb
from nvsm.engine import Engine, parallel_info, run_file_sections
from nvsm.evaluation import check_crops, evaluate, extract, extract_features, metrics_markdown
from nvsm.geometry import project_points
from nvsm.losses import vertex_contrastive_terms
from nvsm.memory import sample_features
from nvsm.mesh import CATEGORY_DIMENSIONS, vertex_visibility
from nvsm.model import ModelConfig, PoseModel
from nvsm.render import rasterize
from nvsm.settings import defaults_of
from nvsm.validate import check_finite_loss

__all__ = [
    "CHECKPOINT_SECONDS",
    "RESUME_FREE",
    "EpochStage",
    "TrainConfig",
    "build_optimizer",
    "model_config_for",
    "train",
    "train_pass",
    "train_step",
    "vertex_targets",
    # moved to modules of their own (nvsm.devices, nvsm.engine, nvsm.evaluation), importable from
    # here as before (nvsm.nvsm imports them from here)
    "check_crops",
    "check_device",
    "evaluate",
    "extract",
    "extract_features",
    "metrics_markdown",
    "parallel_info",
    "peak_rss_mb",
    "run_file_sections",
]

log = logging.getLogger(__name__)


def model_config_for(cfg: TrainConfig, ds: Dataset, split: Split) -> ModelConfig:
    gen = ds.meta.get("generator", {})
    ranges = gen.get("cuboid_ranges", {}).get(cfg.category)
    if ranges is None:
        if cfg.category not in CATEGORY_DIMENSIONS:
            raise ValueError(f"{ds.root}: no cuboid ranges for {cfg.category!r} in dataset.json and no default")
        ranges = CATEGORY_DIMENSIONS[cfg.category]
        log.warning("dataset has no cuboid for %s: using the default box %s", cfg.category, ranges)
    r0 = split.records[0]
    radial = None
    if cfg.mesh == "car":
        radial = mesh_radial_for(ds, cfg.category, ranges, cfg.n_vertices)
    return ModelConfig(
        category=cfg.category,
        mesh=cfg.mesh,
        mesh_radial=None if radial is None else tuple(radial),
        cuboid_ranges=tuple(tuple(x) for x in ranges),
        crop_size=(r0.height, r0.width),
        focal=float(r0.focal),
        backbone=cfg.backbone,
        dim=cfg.dim,
        n_vertices=cfg.n_vertices,
        momentum=cfg.momentum,
        clutter_size=cfg.clutter_size,
    )


def vertex_targets(
    model: PoseModel, poses: torch.Tensor, principal: torch.Tensor, backend: str = "auto"
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Vertex projections ``uv (B, V, 2)`` float32 (crop pixels), visibility ``(B, V)`` and the
    rendered cuboid's coverage on the feature grid ``(B, h, w)`` for a batch of labelled crops
    (``poses (B, 4)``, ``principal (B, 2)`` on any device), all on the model's device (``"auto"``
    rasterises with ``gl`` on the CPU, ``torch`` on CUDA)."""
    dev = model.device
    verts = model.vertices
    faces = model.faces
    poses = poses.to(dev)
    cam = model.crop_camera(principal.to(dev).double())
    with torch.no_grad():
        uv, _ = project_points(verts, poses, cam)
        vis = vertex_visibility(model.mesh, poses, cam, backend=backend)
        frags, _, _ = rasterize(verts, faces, poses, cam.for_stride(model.stride), backend)
    return uv.float(), vis, frags.mask


def background_cells(covered: torch.Tensor, n: int, gen: torch.Generator) -> torch.Tensor:
    """``(B, n)`` flat indices of random feature-grid cells outside the rendered object, drawn with
    replacement from ``gen`` image by image (every cell where an image is covered everywhere).

    Args:
        covered: ``(B, h, w)`` bool, the rendered cuboid's coverage on the feature grid.
        n: cells per image.
        gen: the generator (CPU) the draws come from, ``n`` per image in batch order.
    """
    b, h, w = covered.shape
    out = []
    for i in range(b):
        free = torch.nonzero(~covered[i].reshape(-1)).squeeze(1)
        if free.numel() == 0:
            free = torch.arange(h * w, device=covered.device)
        out.append(free[torch.randint(free.numel(), (n,), generator=gen).to(covered.device)])
    return torch.stack(out) if out else torch.zeros(0, n, dtype=torch.long)


def gather_cells(fmap: torch.Tensor, cells: torch.Tensor) -> torch.Tensor:
    """``(B, n, D)`` the features of ``fmap (B, D, h, w)`` at the flat cell indices ``cells (B, n)``."""
    flat = fmap.flatten(2)  # (B, D, hw)
    cells = cells.to(fmap.device)
    if fmap.shape[0] == 0:
        return fmap.new_zeros(0, cells.shape[1], fmap.shape[1])
    return torch.stack([flat[i, :, cells[i]].T for i in range(fmap.shape[0])])


def sample_background(fmap: torch.Tensor, covered: torch.Tensor, n: int, gen: torch.Generator) -> torch.Tensor:
    """``(B, n, D)`` features at random cells outside the rendered object (with replacement if few):
    :func:`background_cells` of ``covered (B, h, w)`` gathered from ``fmap (B, D, h, w)``."""
    return gather_cells(fmap, background_cells(covered, n, gen))


def train_step(
    model: PoseModel,
    batch,
    cfg: TrainConfig,
    scale: float,
    gen: torch.Generator,
    optimizer,
    scaler=None,
    net: torch.nn.Module | None = None,
) -> dict[str, float]:
    """One contrastive step on a batch (the module docstring's steps 1-5); returns its statistics.

    Args:
        model: the model; its banks are updated in place.
        batch: ``(images (B, 3, H, W), poses (B, 4), principal (B, 2), index (B,))`` from
            :class:`~nvsm.data.images.PoseImages`: the **global** batch.
        cfg: the training settings.
        scale: the crop scale (focal / 3000) the neighbour radius is scaled with.
        gen: the generator of the background cells (``cfg.bg_per_image`` draws per image).
        optimizer, scaler: from :func:`build_optimizer`.
        net: under ``torchrun``, the data-parallel backbone (:func:`nvsm.parallel.data_parallel`);
            ``None`` in one process.

    Under a process group each rank computes the step on its contiguous shard of the global batch
    (:func:`nvsm.dist.shard`), and the result is the one-process step on the whole batch: the
    background cells are drawn for the whole batch (the same draws on every rank; each takes its
    shard's), each rank's loss is weighted by its share of the batch's visible vertices and
    background products so that DDP's gradient mean is the whole batch's gradient, the vertex bank's
    moving average sums every rank's features, and the clutter bank receives every rank's
    background features in rank order. The returned statistics are the whole batch's.

    Raises:
        ValueError: under a process group, a global batch with fewer images than ranks, or no
            data-parallel ``net``.
    """
    images, poses, principal, _ = batch
    dev = torch.device(cfg.device)
    world = dist.world_size()
    n_global = int(images.shape[0])
    part = _rank_part(n_global, net)
    images, poses, principal = (t[part.start : part.stop] for t in (images, poses, principal))
    uv, vis, covered = vertex_targets(model, poses, principal)
    images = images.to(dev, non_blocking=True)
    if cfg.channels_last:
        images = images.contiguous(memory_format=torch.channels_last)
    use_amp = scaler is not None
    with torch.autocast(device_type=dev.type, dtype=torch.float16, enabled=use_amp):
        fmap = model.features(images) if net is None else net(images)
    fmap = fmap.float()
    vf = sample_features(fmap, uv.to(dev), model.stride)
    if world > 1:  # the whole batch's draws, every rank the same; this rank's shard of them
        cov_all = dist.all_gather_cat(covered.to(torch.uint8)).bool()
        bg = gather_cells(fmap, background_cells(cov_all, cfg.bg_per_image, gen)[part.start : part.stop])
    else:
        bg = sample_background(fmap, covered, cfg.bg_per_image, gen)
    ce, rep, stats = vertex_contrastive_terms(
        vf,
        vis.to(dev),
        model.memory.features,
        uv.to(dev),
        clutter=model.clutter.features(),
        background=bg,
        temperature=cfg.temperature,
        radius=cfg.radius * scale,
        clutter_weight=cfg.clutter_weight,
        bg_weight=cfg.bg_weight,
    )
    if world > 1:
        loss, stats = _share_weighted_loss(ce, rep, stats, int(vis.sum()), images.shape[0], n_global, cfg.bg_weight)
    else:
        loss = ce if rep is None else ce + cfg.bg_weight * rep
        stats["loss"] = float(loss.detach())
    _optimizer_step(loss, optimizer, scaler)
    model.memory.update(vf.detach(), vis.to(dev), across_ranks=True)
    model.clutter.push(dist.all_gather_cat(bg.detach().reshape(-1, bg.shape[-1])))
    return stats


def _rank_part(n_global: int, net: torch.nn.Module | None) -> range:
    """This rank's contiguous share of a global batch of ``n_global`` images (all of them in one
    process, :func:`nvsm.dist.shard` under a process group).

    Raises:
        ValueError: under a process group, fewer images than ranks, or no data-parallel ``net``.
    """
    world = dist.world_size()
    if world == 1:
        return range(n_global)
    if net is None:
        raise ValueError("net: under torchrun train_step needs the data-parallel backbone (parallel.data_parallel)")
    if n_global < world:
        raise ValueError(
            f"batch_size: a global batch of {n_global} images cannot be split over {world} processes; "
            f"launch at most {n_global} (torchrun --nproc-per-node) or raise --batch-size"
        )
    return dist.shard(n_global)


def _optimizer_step(loss: torch.Tensor, optimizer, scaler=None) -> None:
    """Back-propagate ``loss`` and step ``optimizer`` (through the ``GradScaler`` on CUDA, which skips
    an overflowing step itself)."""
    optimizer.zero_grad(set_to_none=True)
    if scaler is not None:
        scaler.scale(loss).backward()
        scaler.step(optimizer)
        scaler.update()
    else:
        loss.backward()
        optimizer.step()


def _share_weighted_loss(
    ce: torch.Tensor,
    rep: torch.Tensor | None,
    stats: dict[str, float],
    n_visible: int,
    n_local: int,
    n_global: int,
    bg_weight: float,
) -> tuple[torch.Tensor, dict[str, float]]:
    """This rank's loss, weighted so that DDP's mean of the ranks' gradients is the gradient of the
    whole batch's loss, and the whole batch's statistics.

    ``ce`` is a mean over this rank's ``n_visible`` visible vertices and ``rep`` over its
    ``n_local`` images' products: the batch's loss is ``sum_r (P_r / P) ce_r + bg_weight sum_r
    (B_r / B) rep_r``; DDP divides the summed gradients by the world size ``W``, so each rank
    back-propagates ``W`` times its share.
    """
    world = dist.world_size()
    r = 0.0 if rep is None else stats["background"]
    tot = dist.all_reduce_sum(
        torch.tensor(
            [n_visible, n_visible * stats["contrastive"], n_local * r, n_visible * stats["vertex_accuracy"]],
            dtype=torch.float64,
        )
    ).tolist()
    p_all = tot[0]
    loss = ce * (world * n_visible / p_all)
    out = {"contrastive": tot[1] / p_all, "vertex_accuracy": tot[3] / p_all}
    if rep is not None:
        loss = loss + rep * (world * bg_weight * n_local / n_global)
        out["background"] = tot[2] / n_global
    out["loss"] = out["contrastive"] + bg_weight * out.get("background", 0.0)
    return loss, {k: out[k] for k in stats} | {"loss": out["loss"]}


def train_pass(
    model: PoseModel,
    loader,
    cfg: TrainConfig,
    scale: float,
    gen: torch.Generator,
    optimizer,
    scaler=None,
    desc: str = "training",
    progress: bool = True,
    net: torch.nn.Module | None = None,
) -> dict[str, float]:
    """One pass of :func:`train_step` over ``loader`` (model in train mode, a progress bar on rank
    0 only); returns the mean of each statistic. Under ``torchrun`` every rank iterates the same
    ``loader`` (the global batches, in the same order: same seeds) and passes the data-parallel
    backbone ``net`` (:func:`nvsm.parallel.data_parallel`)."""
    model.train()
    sums: dict[str, float] = {}
    n = 0
    bar = tqdm(loader, desc=desc, disable=not progress or not dist.is_main(), leave=False)
    for batch in bar:
        st = train_step(model, batch, cfg, scale, gen, optimizer, scaler, net)
        if scaler is None:  # (AMP's scaler skips an overflowing step itself)
            check_finite_loss(st, desc)  # stops a diverged run; its last good checkpoint is kept
        n += 1
        for k, v in st.items():
            sums[k] = sums.get(k, 0.0) + v
        bar.set_postfix(loss=f"{st['loss']:.3f}", acc=f"{st['vertex_accuracy']:.2f}")
    return {k: v / max(n, 1) for k, v in sums.items()}


def build_optimizer(model: PoseModel, cfg: TrainConfig):
    """Move the model to ``cfg.device`` (channels-last if set), freeze the early stages and return
    ``(Adam over the trainable backbone parameters, GradScaler or None)``."""
    dev = torch.device(cfg.device)
    model.to(dev)
    if cfg.channels_last:
        model.backbone.to(memory_format=torch.channels_last)
    if cfg.freeze_stages != 0:
        n_frozen = model.backbone.freeze_early(cfg.freeze_stages)
        log.debug(
            "froze %d backbone parameters (stem + %s stages)",
            n_frozen,
            "all" if cfg.freeze_stages < 0 else cfg.freeze_stages,
        )
    params: list = [p for p in model.backbone.parameters() if p.requires_grad]
    if cfg.trunk_lr_scale != 1.0:  # two groups (one group otherwise: checkpoints of earlier runs still resume)
        trunk = {id(p) for p in model.backbone.trunk_parameters()}
        groups = [
            {"params": [p for p in params if id(p) not in trunk], "lr": cfg.lr},
            {"params": [p for p in params if id(p) in trunk], "lr": cfg.lr * cfg.trunk_lr_scale},
        ]
        params = [g for g in groups if g["params"]]
    opt = torch.optim.Adam(params, lr=cfg.lr, weight_decay=cfg.weight_decay, foreach=True)
    scaler = torch.amp.GradScaler("cuda") if (cfg.amp and dev.type == "cuda") else None
    return opt, scaler


CHECKPOINT_SECONDS = 30.0
"""Least time between two checkpoints of :func:`train` (the last epoch is always saved)."""

RESUME_FREE = ("epochs", "max_minutes", "device", "num_workers")
"""Settings a resumed run may change (how long and where it trains, not what it learns)."""


class EpochStage:
    """NeMo's stage (:class:`nvsm.engine.Stage`): every unit one :func:`train_pass` over the
    labelled images, shuffled (the loader's seed comes from torch's global generator, which every
    checkpoint keeps) and mirrored with probability 0.5 (``data.rng``); the background cells come
    from ``gen``. Both generators are saved in each checkpoint (``flip_rng``, ``background_rng``):
    a resumed run draws what the uninterrupted one would (checkpoints from before they were saved
    re-seed them per start epoch)."""

    def __init__(self, cfg: TrainConfig, split: Split, records: Sequence[Annotation], scale: float, start: int):
        self.cfg, self.scale = cfg, scale
        self.data = PoseImages(split, records, flip=cfg.flip, seed=cfg.seed + start)
        self.loader = torch.utils.data.DataLoader(
            self.data,
            batch_size=min(cfg.batch_size, len(self.data)),
            shuffle=True,
            drop_last=len(self.data) > cfg.batch_size,
            num_workers=cfg.num_workers,
        )
        self.gen = torch.Generator().manual_seed(cfg.seed + 1000 * start)

    def run_unit(self, engine: Engine, unit: int) -> dict[str, float]:
        cfg = self.cfg
        desc = f"{cfg.method} {cfg.category} epoch {unit + 1}/{cfg.epochs}"
        return train_pass(
            engine.model,
            self.loader,
            cfg,
            self.scale,
            self.gen,
            engine.optimizer,
            engine.scaler,
            desc,
            engine.progress,
            engine.net,
        )

    def state(self) -> dict[str, Any]:
        return {"flip_rng": self.data.rng.bit_generator.state, "background_rng": self.gen.get_state()}

    def load_state(self, checkpoint: Mapping[str, Any]) -> None:
        if "flip_rng" in checkpoint:
            self.data.rng.bit_generator.state = checkpoint["flip_rng"]
            self.gen.set_state(checkpoint["background_rng"])


def train(
    cfg: TrainConfig,
    out: str | Path,
    progress: bool = True,
    records: Sequence[Annotation] | None = None,
    model: PoseModel | None = None,
) -> Path:
    """Train (or resume) a NeMo run in ``out`` through the engine (:class:`nvsm.engine.Engine`);
    returns the run folder.

    One process at a time trains in a folder (:func:`nvsm.io.run_lock`); ``config.json`` and
    ``config.yaml`` are written before the first epoch. A run killed before its first checkpoint
    starts over with a fresh ``log.jsonl``; a finished run asked for no more epochs than it has is
    left as it is (a log line says so). ``records`` replaces the few-shot selection of ``cfg`` (the
    protocol's labelled + pseudo-labelled images); ``model`` an initial model.

    Under ``torchrun --nproc-per-node N`` (``WORLD_SIZE`` > 1) it trains data-parallel
    (docs/distributed.md): ``cfg.batch_size`` is the global batch, every rank iterates the same
    shuffled global batches (the same seeds on every rank) and takes its shard (:func:`train_step`),
    so N processes train the model one process would, to float rounding. Only rank 0 writes in the
    folder; ``config.json`` records the world size and the ranks' seeds
    (:func:`nvsm.engine.parallel_info`). The checkpoint holds global state only: a run resumes under
    any number of processes.

    Raises:
        ValueError: ``cfg.method`` is not ``"nemo"``, a resumed run folder whose config differs, an
            unknown category, bad data.
        nvsm.io.FolderInUseError: another process trains in ``out``.
        nvsm.io.CheckpointError: ``out/checkpoint.pt`` is damaged or unsafe.
    """
    if cfg.method != "nemo":
        raise ValueError(
            f"method: train() trains NeMo, but TrainConfig.method is {cfg.method!r}; train that method with "
            f"nvsm.methods.get_method({cfg.method!r}).train (or `nvsm train --method {cfg.method}`)"
        )
    opened = Engine.open(
        out,
        "nvsm train",
        log_name="log.jsonl",
        unit="epoch",
        device=cfg.device,
        progress=progress,
        max_minutes=cfg.max_minutes,
        checkpoint_seconds=CHECKPOINT_SECONDS,
        logger=log,
    )
    with opened as eng:
        _train_in(eng, cfg, records, model)
    return Path(out)


def _train_in(eng: Engine, cfg: TrainConfig, records: Sequence[Annotation] | None, model: PoseModel | None) -> None:
    ds = Dataset(cfg.data)
    if cfg.category not in ds.categories:
        raise ValueError(f"category: {cfg.category!r} is not in {cfg.data} (it has {ds.categories})")
    split = ds.split(cfg.category, "train", nonempty=True)
    recs = list(records) if records is not None else select_records(split, cfg.shots, cfg.split_seed)
    resolved = {"train": asdict(cfg), "n_images": len(recs), "image_ids": sorted(r.id for r in recs)}
    world = dist.world_size()
    if min(cfg.batch_size, len(recs)) < world:
        raise ValueError(
            f"batch_size: a global batch of {min(cfg.batch_size, len(recs))} images cannot be split over {world} "
            "processes; launch fewer (torchrun --nproc-per-node) or raise --batch-size"
        )
    mcfg = model_config_for(cfg, ds, split)  # from the data alone (the car mesh's sampling has its own seeds)
    defaults = {"train": defaults_of(TrainConfig)}
    sections = run_file_sections(cfg)
    if not eng.begin(resolved, ("train",), RESUME_FREE, cfg.epochs, defaults, sections, mcfg.to_dict(), cfg.seed):
        return
    if world > 1:  # this rank's device (cuda:LOCAL_RANK); the recorded settings keep the one asked for
        cfg = replace(cfg, device=str(eng.device))
    eng.seed(cfg.seed)  # the same on every rank: the shuffle and the model's initialisation are global
    if model is None:
        model = PoseModel(mcfg, pretrained=cfg.pretrained)
    opt, scaler = build_optimizer(model, cfg)
    start_epoch, _ = eng.setup(model, opt, scaler)  # checkpoints can lag the log: its later rows go
    stopped = eng.run_units(EpochStage(cfg, split, recs, mcfg.focal / 3000.0, start_epoch), cfg.epochs)
    if eng.writes:
        extra = {"train_config": asdict(cfg), "train_seconds": eng.elapsed(), "stopped_early": stopped}
        model.save(eng.path / "model.pt", cfg.method, extra)
