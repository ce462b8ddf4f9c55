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

import logging
import math
import time
from collections.abc import Sequence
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
from nvsm.io import CheckpointError, json_text, load_checkpoint, save_checkpoint, write_text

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


def bins_to_pose(bins: torch.Tensor, bin_deg: float, distance: float = 5.0) -> torch.Tensor:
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


def train_classifier(
    cfg: ClassifierConfig,
    items: Sequence[tuple[Split, Annotation]],
    out: str | Path | None = None,
    progress: bool = True,
) -> PoseClassifier:
    """Train a classifier on ``(split, record)`` pairs (one category: Spec; several: Gene).

    Writes ``classifier.pt`` and ``log.jsonl`` into ``out`` when given.

    Raises:
        ValueError: no training images.
    """
    if not items:
        raise ValueError("train_classifier: no training images")
    torch.manual_seed(cfg.seed)
    cats = sorted({s.category for s, _ in items})
    model = PoseClassifier(cfg, cats).to(cfg.device)
    data = PoseImages.from_items(items, cfg.flip, cfg.seed)
    model.input_size = data.size
    gen = torch.Generator().manual_seed(cfg.seed)
    bs = min(cfg.batch_size, len(data))
    sampler = torch.utils.data.RandomSampler(data, replacement=True, num_samples=cfg.steps * bs, generator=gen)
    loader = torch.utils.data.DataLoader(data, batch_size=bs, sampler=sampler, drop_last=True)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    model.train()
    t0 = time.perf_counter()
    rows = []
    bar = tqdm(loader, desc=f"classifier {'+'.join(cats)} ({len(data)} images)", disable=not progress, leave=False)
    for step, (img, pose, _, _) in enumerate(bar):
        target = pose_to_bins(pose.double(), cfg.bin_deg).to(cfg.device)
        logits = model(img.to(cfg.device))
        loss = sum(F.cross_entropy(lg, target[:, k]) for k, lg in enumerate(logits))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if step % 20 == 0 or step == cfg.steps - 1:
            rows.append({"step": step + 1, "loss": float(loss.detach()), "seconds": round(time.perf_counter() - t0, 1)})
            bar.set_postfix(loss=f"{float(loss.detach()):.3f}")
    model.eval()
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        write_text(out / "log.jsonl", "".join(json_text(r) + "\n" for r in rows), "training log")
        model.save(out / "classifier.pt", {"n_images": len(data), "train_seconds": time.perf_counter() - t0})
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
