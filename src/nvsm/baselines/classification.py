"""Pose as classification (the paper's Res50-Spec / Res50-Gene baselines, after StarMap's protocol).

The backbone's trunk (ImageNet weights), global average pooling, and one linear layer that
classifies the discretised azimuth, elevation and in-plane rotation (``bin_deg`` wide bins:
azimuth over ``[0, 360)``, elevation and theta over ``[-90, 90)``); the prediction is the centre of
each most probable bin. Training: cross-entropy on the three heads, horizontal flips with the pose
``(2 pi - a, e, -theta)``.

* **Spec**: one classifier per category (``categories = (c,)``).
* **Gene**: one classifier shared by all categories (trained on all their labelled images
  together, the same heads for every category).

The confidence of a prediction is the product of the three heads' top probabilities (what the
pseudo-label protocol of :mod:`nvsm.baselines.protocol` thresholds).

The trunk is any registered backbone's pooled trunk (:func:`nvsm.backbones.build_pooled_trunk`);
the default is ``effnet-lite0`` (offline); ``resnet50`` is the paper's and needs its torchvision
weights (see :mod:`nvsm.backbones`).
"""

from __future__ import annotations

import json
import logging
import math
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn
from tqdm import tqdm

from nvsm.backbones import build_pooled_trunk
from nvsm.configs.classifier import ClassifierConfig, n_bins
from nvsm.data.format import Annotation, Split
from nvsm.data.images import PoseImages
from nvsm.engine import Engine
from nvsm.geometry import CANONICAL_DISTANCE
from nvsm.io import CheckpointError, json_default, json_text, load_checkpoint, save_checkpoint

log = logging.getLogger(__name__)


def pose_to_bins(poses: torch.Tensor, bin_deg: float) -> torch.Tensor:
    """``(B, 4)`` poses -> ``(B, 3)`` bin indices of azimuth, elevation, theta."""
    na, ne, nt = n_bins(bin_deg)
    b = math.radians(bin_deg)
    az = torch.remainder(poses[:, 0], 2 * math.pi)
    ia = torch.div(az, b, rounding_mode="floor").long().clamp(0, na - 1)
    ie = torch.div(poses[:, 1] + math.pi / 2, b, rounding_mode="floor").long().clamp(0, ne - 1)
    it = torch.div(poses[:, 2] + math.pi / 2, b, rounding_mode="floor").long().clamp(0, nt - 1)
    return torch.stack([ia, ie, it], 1)


def bins_to_pose(bins: torch.Tensor, bin_deg: float, distance: float = CANONICAL_DISTANCE) -> torch.Tensor:
    """``(B, 3)`` bin indices -> ``(B, 4)`` poses at the bin centres."""
    b = math.radians(bin_deg)
    c = (bins.double() + 0.5) * b
    return torch.stack(
        [c[:, 0], c[:, 1] - math.pi / 2, c[:, 2] - math.pi / 2, torch.full_like(c[:, 0], distance)], 1
    ).float()


class PoseClassifier(nn.Module):
    """Trunk + one linear layer giving azimuth / elevation / theta logits.

    ``forward(images)`` -> ``(logits_az (B, na), logits_el (B, ne), logits_th (B, nt))``.
    """

    def __init__(self, cfg: ClassifierConfig, categories: Sequence[str]):
        super().__init__()
        self.cfg = cfg
        self.categories = tuple(categories)
        self.trunk = build_pooled_trunk(cfg.backbone, cfg.pretrained)
        self.bins = n_bins(cfg.bin_deg)
        self.head = nn.Linear(self.trunk.dim, sum(self.bins))
        self.input_size: tuple[int, int] | None = None
        """``(H, W)`` that crops are padded to (set by training)."""

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return tuple(self.head(self.trunk(images)).split(self.bins, dim=1))

    @torch.no_grad()
    def predict(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(poses (B, 4), confidence (B,))`` for ``(B, 3, H, W)`` crops in [0, 1]."""
        probs = [F.softmax(x.float(), dim=1) for x in self(images)]
        top = [p.max(1) for p in probs]
        bins = torch.stack([t.indices for t in top], 1)
        conf = top[0].values * top[1].values * top[2].values
        return bins_to_pose(bins, self.cfg.bin_deg), conf

    def save(self, path: str | Path, extra: dict[str, Any] | None = None) -> None:
        ck = {
            "format": 1,
            "method": "classification",
            "config": asdict(self.cfg),
            "categories": list(self.categories),
            "input_size": self.input_size,
            "state": self.state_dict(),
            **(extra or {}),
        }
        save_checkpoint(ck, path, what="model")

    @staticmethod
    def load(path: str | Path) -> PoseClassifier:
        """Load a saved classifier without running code from the file.

        Raises:
            CheckpointError: (a ``ValueError``) missing, damaged, unsafe, or not a classifier's checkpoint.
        """
        ck = load_checkpoint(path, what="model")
        if ck.get("method") != "classification":
            raise CheckpointError(f"{path}: not a classification-baseline checkpoint")
        cfg = ClassifierConfig(**{**ck["config"], "pretrained": False})
        m = PoseClassifier(cfg, ck["categories"])
        m.load_state_dict(ck["state"])
        m.input_size = tuple(ck["input_size"]) if ck.get("input_size") else None
        return m


RESUME_FREE = ("device",)
"""Settings a resumed classifier run may change."""
CHECKPOINT_SECONDS = 30.0
"""Least time between two checkpoints of :func:`train_classifier` (the last step is always saved)."""
LOG_EVERY = 20
"""Steps between two rows of a classifier run's ``log.jsonl`` (and its last step)."""


class ClassifierSteps:
    """The classifier's stage (:class:`nvsm.engine.Stage`): every unit one cross-entropy step on a
    batch drawn with replacement (``RandomSampler`` seeded with ``cfg.seed``), mirrored with
    probability 0.5 (``data.rng``).

    The whole run's image order is drawn up front, as the sampler draws it (its generator serves
    nothing else), so a run resumed at step ``start`` takes the batches the uninterrupted run took
    from there; the loader's iterator is made at once (it draws its base seed from torch's
    generator, as the uninterrupted run did before its first step; a resumed run's torch generator
    is then set from the checkpoint), and the flips' generator is saved in each checkpoint."""

    def __init__(self, cfg: ClassifierConfig, data: PoseImages, start: int, desc: str, progress: bool) -> None:
        self.cfg, self.data = cfg, data
        bs = min(cfg.batch_size, len(data))
        gen = torch.Generator().manual_seed(cfg.seed)
        order = list(torch.utils.data.RandomSampler(data, replacement=True, num_samples=cfg.steps * bs, generator=gen))
        loader = torch.utils.data.DataLoader(data, batch_size=bs, sampler=order[start * bs :], drop_last=True)
        self.batches = iter(loader)
        self.bar = tqdm(total=cfg.steps, initial=start, desc=desc, disable=not progress, leave=False)

    def run_unit(self, engine: Engine, unit: int) -> dict[str, float] | None:
        cfg, model, opt = self.cfg, engine.model, engine.optimizer
        img, pose, _, _ = next(self.batches)
        target = pose_to_bins(pose.double(), cfg.bin_deg).to(cfg.device)
        logits = model(img.to(cfg.device))
        loss = sum(F.cross_entropy(lg, target[:, k]) for k, lg in enumerate(logits))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        self.bar.update(1)
        if unit % LOG_EVERY and unit != cfg.steps - 1:
            return None
        self.bar.set_postfix(loss=f"{float(loss.detach()):.3f}")
        return {"loss": float(loss.detach())}

    def state(self) -> dict[str, Any]:
        return {"flip_rng": self.data.rng.bit_generator.state}

    def load_state(self, checkpoint: Mapping[str, Any]) -> None:
        if "flip_rng" in checkpoint:
            self.data.rng.bit_generator.state = checkpoint["flip_rng"]


def run_file(cfg: ClassifierConfig, categories: Sequence[str], n_images: int) -> dict[str, Any]:
    """What a classifier run's ``config.yaml`` holds: every setting of ``cfg`` (section
    ``classifier``), the categories it classifies and how many labelled images it trains on."""
    settings = json.loads(json_text(asdict(cfg), default=json_default))
    return {"classifier": settings, "categories": list(categories), "n_images": n_images}


def train_classifier(
    cfg: ClassifierConfig,
    items: Sequence[tuple[Split, Annotation]],
    out: str | Path | None = None,
    progress: bool = True,
) -> PoseClassifier:
    """Train (or resume) a classifier on ``(split, record)`` pairs (one category: Spec; several:
    Gene) in the run folder ``out`` through the engine (:class:`nvsm.engine.Engine`): ``config.json``
    and ``config.yaml`` (:func:`run_file`) at the start, ``checkpoint.pt`` at most every
    :data:`CHECKPOINT_SECONDS` and after the last step
    (a run stopped and resumed trains as the uninterrupted one), ``log.jsonl`` (a row every
    :data:`LOG_EVERY` steps) and ``classifier.pt``. A finished run is loaded, not retrained.
    ``out=None`` trains in a temporary folder.

    Raises:
        ValueError: no training images, or ``out`` holds a run with other settings or images.
        nvsm.io.FolderInUseError: another process trains in ``out``.
    """
    if not items:
        raise ValueError("train_classifier: no training images")
    if out is None:
        with tempfile.TemporaryDirectory(prefix="nvsm-classifier-") as tmp:
            return train_classifier(cfg, items, tmp, progress)
    cats = sorted({s.category for s, _ in items})
    resolved = {
        "classifier": asdict(cfg),
        "categories": cats,
        "n_images": len(items),
        "image_ids": sorted(f"{s.category}/{r.id}" for s, r in items),
    }
    opened = Engine.open(
        out,
        "classifier training",
        unit="step",
        device=cfg.device,
        checkpoint_seconds=CHECKPOINT_SECONDS,
        model_name="classifier.pt",
        logger=log,
    )
    with opened as eng:
        if not eng.begin(resolved, ("classifier",), RESUME_FREE, cfg.steps, sections=run_file(cfg, cats, len(items))):
            return PoseClassifier.load(eng.path / "classifier.pt").to(cfg.device)
        eng.seed(cfg.seed)
        model = PoseClassifier(cfg, cats).to(cfg.device)
        data = PoseImages.from_items(items, cfg.flip, cfg.seed)
        model.input_size = data.size
        start = eng.checkpoint_in["done"] if eng.checkpoint_in is not None else 0
        stage = ClassifierSteps(cfg, data, start, f"classifier {'+'.join(cats)} ({len(data)} images)", progress)
        opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        eng.setup(model, opt, parallel=False)
        model.train()
        eng.run_units(stage, cfg.steps)
        stage.bar.close()
        model.eval()
        model.save(eng.path / "classifier.pt", {"n_images": len(data), "train_seconds": eng.elapsed()})
    return model


@torch.no_grad()
def predict_records(
    model: PoseClassifier, split: Split, records: Sequence[Annotation], batch_size: int = 32, progress: bool = False
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(poses (N, 4), confidence (N,))`` of the records' crops."""
    model.eval()
    # pad as in training (Gene: to the largest crop)
    data = PoseImages.from_items(
        [(split, r) for r in records], size=tuple(model.input_size) if model.input_size is not None else None
    )
    out_p, out_c = [], []
    for s in tqdm(range(0, len(data), batch_size), desc="classify", disable=not progress, leave=False):
        x = torch.stack([data[i][0] for i in range(s, min(s + batch_size, len(data)))])
        p, c = model.predict(x.to(model.cfg.device))
        out_p.append(p.cpu())
        out_c.append(c.cpu())
    return torch.cat(out_p), torch.cat(out_c)
