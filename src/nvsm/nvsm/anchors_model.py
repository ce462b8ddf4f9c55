"""The ``anchors`` method: a pose model without feature training, ImageNet trunk features and mesh
features from the labelled images (eq. 7), then render-and-compare as for NeMo."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path

import torch

from nvsm.backbones import PRETRAINED_STRIDES, check_strides
from nvsm.data.format import Dataset
from nvsm.data.images import PoseImages
from nvsm.data.splits import select_records
from nvsm.engine import run_file_sections, write_run_file
from nvsm.evaluation import extract
from nvsm.geometry import Camera
from nvsm.io import json_default, json_text, write_text
from nvsm.model import ModelConfig, PoseModel
from nvsm.nvsm.anchors import anchor_mesh_features, anchor_views
from nvsm.nvsm.inputs import readable
from nvsm.render import rasterize
from nvsm.run import seed_everything
from nvsm.train import model_config_for

log = logging.getLogger(__package__)


def background_cells(
    model: PoseModel, fmaps: torch.Tensor, poses: torch.Tensor, principal: torch.Tensor, per_image: int, seed: int
) -> torch.Tensor | None:
    """Up to ``per_image`` random feature cells per labelled view ``fmaps (A, C, h, w)`` outside the
    cuboid rendered at its pose, shuffled and cut to the clutter bank's size: ``(K, C)``, or ``None``
    when no view has a free cell."""
    grid = Camera(model.config.focal, model.config.crop_size, principal.double()).for_stride(model.stride)
    frags, _, _ = rasterize(model.vertices, model.faces, poses.float(), grid, "auto")
    gen = torch.Generator().manual_seed(seed)
    cells = fmaps.permute(0, 2, 3, 1)  # (A, h, w, C)
    picked = []
    for i in range(cells.shape[0]):
        free = torch.nonzero(~frags.mask[i].reshape(-1)).squeeze(1)
        if free.numel():
            pick = free[torch.randperm(free.numel(), generator=gen)[:per_image]]
            picked.append(cells[i].reshape(-1, cells.shape[-1])[pick])
    if not picked:
        return None
    bg = torch.cat(picked)
    return bg[torch.randperm(bg.shape[0], generator=gen)[: model.config.clutter_size]]


def fit_anchors(
    cfg,
    out: str | Path = "runs/anchors",
    progress: bool = True,
    strides: Sequence[int] = PRETRAINED_STRIDES,
    clutter_per_image: int = 20,
) -> Path:
    """The ``anchors`` method: a pose model whose features are the ImageNet trunk's own maps
    (``feature_source="imagenet"``, never trained) and whose vertex features are eq. 7's mean over
    the labelled images (:func:`~nvsm.nvsm.anchors.anchor_mesh_features`, mirrored copies included
    when ``cfg.flip``); its clutter bank holds up to ``clutter_per_image`` feature cells per labelled
    view outside the rendered cuboid (NeMo's loss needs it: ImageNet features are non-negative, so
    every cell would otherwise favour poses that cover more cells). Pose is then render-and-compare
    as for NeMo.

    Rendered labels are free, so ``cfg.shots=None`` (all of them) is the intended use: the
    measurements in docs/results-real.md found these features carry
    pose from renders to real KITTI cars where features trained on renders do not.

    Writes ``config.yaml`` (the run file, :func:`nvsm.run_file.run_file_sections`) before its work,
    then ``config.json`` and ``model.pt`` (method ``"anchors"``) in ``out``; returns ``out``.

    Raises:
        ValueError: an unknown category, an unreadable labelled image, no labelled image.
    """
    out = Path(out)
    ds = Dataset(cfg.data)
    if cfg.category not in ds.categories:
        raise ValueError(f"category: {cfg.category!r} is not in {cfg.data} (it has {ds.categories})")
    split = ds.split(cfg.category, "train", nonempty=True)
    cache: dict = {}
    anchors, bad = readable(split, select_records(split, cfg.shots, cfg.split_seed), cache)
    if bad:
        raise ValueError(f"{len(bad)} labelled image(s) cannot be read, e.g. {bad[0]}; fix or remove them")
    if not anchors:
        raise ValueError(f"{cfg.data}: no labelled images in {cfg.category}/train")
    write_run_file(out, run_file_sections(cfg))  # the run file first, as every run folder holds it
    seed_everything(cfg.seed)
    base = model_config_for(cfg, ds, split)
    mcfg = ModelConfig(**{**asdict(base), "feature_source": "imagenet", "imagenet_strides": check_strides(strides)})
    model = PoseModel(mcfg, pretrained=cfg.pretrained).eval()
    data = PoseImages(split, anchors, cache=cache)
    with torch.no_grad():
        fa = extract(model.features, data, batch_size=cfg.batch_size, progress=progress, desc="anchor features")
        if cfg.flip:
            fm = extract(model.features, data, flip=True, batch_size=cfg.batch_size, progress=progress, desc="mirrored")
            fa = torch.cat([fa, fm])
    poses, principal = anchor_views(anchors, cfg.flip)
    sigma, seen = anchor_mesh_features(fa, poses, principal, model.mesh, model.crop_camera(), model.stride)
    model.memory.features.copy_(torch.where((seen > 0)[:, None], sigma, model.memory.features))
    model.memory.count.copy_(seen)
    bg = background_cells(model, fa, poses, principal, clutter_per_image, cfg.seed)
    if bg is not None:
        model.clutter.push(bg)
    resolved = {
        "train": asdict(cfg),
        "method": "anchors",
        "n_labelled": len(anchors),
        "anchors": sorted(r.id for r in anchors),
        "imagenet_strides": list(mcfg.imagenet_strides),
        "vertices_seen": int((seen > 0).sum()),
        "model": mcfg.to_dict(),
    }
    write_text(out / "config.json", json_text(resolved, indent=2, default=json_default) + "\n", "run configuration")
    model.save(out / "model.pt", "anchors", {"train_config": asdict(cfg), "train_seconds": 0.0, "stopped_early": False})
    log.info(
        "anchors: %d labelled images (%d views), %d of %d vertices seen, %d clutter cells",
        len(anchors),
        poses.shape[0],
        int((seen > 0).sum()),
        model.mesh.n_vertices,
        int(model.clutter.filled),
    )
    return out
