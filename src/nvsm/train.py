"""Contrastive training of the pose model on labelled images (NeMo), and its evaluation.

One training step (NeMo's recipe, paper eqs. 4-5):

1. extract unit features ``F = Psi(I)`` at stride 8;
2. project the cuboid's vertices with each image's pose and crop camera, find the visible ones
   (z-buffer at crop resolution) and sample ``F`` bilinearly at their projections;
3. sample background features at random cells outside the rendered cuboid;
4. the contrastive loss against the vertex bank and the clutter bank (:mod:`nvsm.losses`);
5. a gradient step on the backbone, then the moving-average update of the vertex bank and a push of
   the background features into the clutter bank.

Images are flipped horizontally with probability 0.5, with the pose ``(2 pi - a, e, -theta)`` and the
principal point mirrored. Every run folder holds ``config.json`` (the resolved configuration),
``checkpoint.pt`` (the latest epoch, with the optimiser, for resuming), ``model.pt`` (the final model),
``log.jsonl`` (one line of statistics per epoch) and the evaluations' JSON and markdown.
"""

from __future__ import annotations

import logging
import math
import resource
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import torch
from tqdm import tqdm

from nvsm import dist
from nvsm.configs.train import TrainConfig
from nvsm.data.format import Annotation, Dataset, DatasetError, Split
from nvsm.data.images import PoseImages
from nvsm.data.shapes import mesh_radial_for
from nvsm.data.splits import select_records
from nvsm.devices import feature_autocast
from nvsm.frontback import annotate_predictions
from nvsm.geometry import pose_error, pose_metrics, project_points
from nvsm.losses import vertex_contrastive_terms
from nvsm.memory import sample_features
from nvsm.mesh import CATEGORY_DIMENSIONS, vertex_visibility
from nvsm.metrics import VIEWPOINTS, coarse_markdown, coarse_viewpoint_metrics, viewpoint_bin
from nvsm.model import ModelConfig, PoseModel
from nvsm.parallel import data_parallel
from nvsm.pose import PoseConfig
from nvsm.render import rasterize
from nvsm.run import RunDir
from nvsm.settings import defaults_of
from nvsm.validate import check_finite_loss

log = logging.getLogger(__name__)


def check_device(name: str, what: str = "device") -> torch.device:
    """The :class:`torch.device` ``name``, if this machine has it.

    Raises:
        ValueError: not a device name, or CUDA/MPS asked for where there is none (naming ``what``).
    """
    try:
        dev = torch.device(name)
    except (RuntimeError, TypeError) as exc:
        raise ValueError(f"{what}: {name!r} is not a device (cpu, cuda, cuda:0, ...): {exc}") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(
                f"{what}: {name!r} asked for, but CUDA is not available on this machine "
                f"(torch {torch.__version__}); use --device cpu"
            )
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ValueError(
                f"{what}: {name!r} asked for, but this machine has {torch.cuda.device_count()} CUDA device(s)"
            )
    if dev.type == "mps" and not torch.backends.mps.is_available():
        raise ValueError(f"{what}: {name!r} asked for, but MPS is not available on this machine; use --device cpu")
    return dev


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far, in MiB (Linux ``ru_maxrss``)."""
    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1)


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
    if world > 1:
        if net is None:
            raise ValueError("net: under torchrun train_step needs the data-parallel backbone (parallel.data_parallel)")
        if n_global < world:
            raise ValueError(
                f"batch_size: a global batch of {n_global} images cannot be split over {world} processes; "
                f"launch at most {n_global} (torchrun --nproc-per-node) or raise --batch-size"
            )
        part = dist.shard(n_global)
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
    optimizer.zero_grad(set_to_none=True)
    if scaler is not None:
        scaler.scale(loss).backward()
        scaler.step(optimizer)
        scaler.update()
    else:
        loss.backward()
        optimizer.step()
    model.memory.update(vf.detach(), vis.to(dev), across_ranks=True)
    model.clutter.push(dist.all_gather_cat(bg.detach().reshape(-1, bg.shape[-1])))
    return stats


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


def train(
    cfg: TrainConfig,
    out: str | Path,
    progress: bool = True,
    records: Sequence[Annotation] | None = None,
    model: PoseModel | None = None,
) -> Path:
    """Train (or resume) a run in ``out``; returns the run folder (:class:`nvsm.run.RunDir`).

    One process at a time trains in a folder (:func:`nvsm.io.run_lock`). A run killed before its
    first checkpoint starts over with a fresh ``log.jsonl``; a finished run asked for no more epochs
    than it has is left as it is (a log line says so).

    Under ``torchrun --nproc-per-node N`` (``WORLD_SIZE`` > 1) it trains data-parallel
    (docs/distributed.md): the process group starts here (:func:`nvsm.dist.init_from_env`; gloo on
    the CPU, NCCL with one GPU per process on CUDA), ``cfg.batch_size`` is the global batch, every
    rank iterates the same shuffled global batches (the same seeds on every rank) and takes its
    shard (:func:`train_step`), so N processes train the model one process would, to float
    rounding. Only rank 0 holds the folder and writes in it; ``config.json`` records the world size
    and the ranks' seeds (:func:`nvsm.dist.rank_seed`). The checkpoint holds global state only: a
    run resumes under any number of processes.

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
    if Path(out).exists() and not Path(out).is_dir():
        raise ValueError(f"--out: {out} is a file, not a run folder; choose another path")
    check_device(cfg.device)
    dev = dist.init_from_env(cfg.device)
    with RunDir.open(out, "nvsm train", log_name="log.jsonl", unit="epoch") as run:
        path = _train_in(run, cfg, progress, records, model, dev)
    dist.barrier()  # every rank returns once rank 0 has written the model
    return path


def parallel_info(seed: int) -> dict[str, Any]:
    """What a run's ``config.json`` records of a data-parallel launch (``{}`` in one process):
    ``{"world_size": N, "rank_seeds": [dist.rank_seed(seed, r) for r < N]}``. Every rank draws the
    global batch's random numbers from the run's ``seed`` (so N ranks reproduce one process); the
    derived per-rank seeds are those of anything a rank draws for itself alone (NeMo's step draws
    nothing of the kind)."""
    n = dist.world_size()
    return {} if n == 1 else {"world_size": n, "rank_seeds": [dist.rank_seed(seed, r) for r in range(n)]}


def _train_in(
    run: RunDir,
    cfg: TrainConfig,
    progress: bool,
    records: Sequence[Annotation] | None,
    model: PoseModel | None,
    dev: torch.device,
) -> Path:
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
    ck = run.resume(resolved, ("train",), RESUME_FREE, cfg.epochs, dev, {"train": defaults_of(TrainConfig)})
    if run.finished:
        return run.path
    if world > 1:  # this rank's device (cuda:LOCAL_RANK); the recorded settings keep the one asked for
        cfg = replace(cfg, device=str(dev))
    run.seed(cfg.seed)  # the same on every rank: the shuffle and the model's initialisation are global
    mcfg = model_config_for(cfg, ds, split)
    scale = mcfg.focal / 3000.0
    if model is None:
        model = PoseModel(mcfg, pretrained=cfg.pretrained)
    opt, scaler = build_optimizer(model, cfg)
    start_epoch, elapsed_before = run.restore(ck, model, opt)  # checkpoints can lag the log: its later rows go
    net = data_parallel(model, dev)  # None in one process
    run.write_config({**resolved, "model": mcfg.to_dict(), **({"parallel": parallel_info(cfg.seed)} if net else {})})
    data = PoseImages(split, recs, flip=cfg.flip, seed=cfg.seed + start_epoch)
    loader = torch.utils.data.DataLoader(
        data,
        batch_size=min(cfg.batch_size, len(data)),
        shuffle=True,
        drop_last=len(data) > cfg.batch_size,
        num_workers=cfg.num_workers,
    )
    gen = torch.Generator().manual_seed(cfg.seed + 1000 * start_epoch)
    if ck is not None and "flip_rng" in ck:  # the generators where the checkpointed run left them: a resumed
        data.rng.bit_generator.state = ck["flip_rng"]  # run trains as the uninterrupted one (checkpoints
        gen.set_state(ck["background_rng"])  # from before they were saved: re-seeded per start epoch)
    t0 = last_save = time.perf_counter()
    stopped = False
    for epoch in range(start_epoch, cfg.epochs):
        means = train_pass(
            model,
            loader,
            cfg,
            scale,
            gen,
            opt,
            scaler,
            f"{cfg.method} {cfg.category} epoch {epoch + 1}/{cfg.epochs}",
            progress,
            net,
        )
        secs = elapsed_before + time.perf_counter() - t0
        row = {"epoch": epoch + 1, "seconds": round(secs, 1), "peak_rss_mb": peak_rss_mb(), **means}
        run.log_row(row)
        every = max(
            1, cfg.epochs // 20
        )  # at most ~20 INFO lines (7 labels x 300 one-step epochs otherwise flood the log)
        log.log(
            logging.INFO if (epoch + 1) % every == 0 or epoch + 1 == cfg.epochs else logging.DEBUG,
            "epoch %d: %s",
            epoch + 1,
            {k: round(v, 4) if isinstance(v, float) else v for k, v in row.items()},
        )
        stop = cfg.max_minutes is not None and secs > 60 * cfg.max_minutes
        stop = bool(dist.broadcast_object(stop))  # rank 0's clock decides for every rank
        # a checkpoint at most every CHECKPOINT_SECONDS (few-shot runs have hundreds of one-step
        # epochs), and always after the last epoch
        if stop or epoch + 1 == cfg.epochs or time.perf_counter() - last_save >= CHECKPOINT_SECONDS:
            run.save_checkpoint(
                model, opt, epoch + 1, secs, flip_rng=data.rng.bit_generator.state, background_rng=gen.get_state()
            )
            last_save = time.perf_counter()
        if stop:
            log.warning("stopping after %.1f minutes (max_minutes=%s)", secs / 60, cfg.max_minutes)
            stopped = True
            break
    if dist.is_main():
        model.save(
            run.path / "model.pt",
            cfg.method,
            {
                "train_config": asdict(cfg),
                "train_seconds": elapsed_before + time.perf_counter() - t0,
                "stopped_early": stopped,
            },
        )
    return run.path


# ------------------------------------------------------------------------------------ evaluation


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
    preds, confs, failed, fb = [], [], [], []
    for s in tqdm(range(0, len(recs), pc.batch_size), desc="pose", disable=not progress, leave=False):
        fm = feats[s : s + pc.batch_size].to(est.device)
        fmm = None if mirrored is None else mirrored[s : s + pc.batch_size].to(est.device)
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
    t_pose = time.perf_counter() - t1
    pred = torch.cat(preds)
    conf = torch.cat(confs)
    if unreadable:  # no pose for an image that was never seen
        bad = torch.tensor([r.id in unreadable for r in recs])
        pred[bad] = float("nan")
        conf[bad] = 0.0
        failed = sorted(set(failed) | set(unreadable))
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
    if fb:
        before, turned = pred.clone(), torch.zeros(n, dtype=torch.long)
        for s, b, t in fb:
            before[s : s + len(t)], turned[s : s + len(t)] = b, t
        out["frontback"] = annotate_predictions(
            predictions, [r.pose if r.has_pose else None for r in recs], before, turned
        )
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
