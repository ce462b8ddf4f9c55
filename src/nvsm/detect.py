"""Finding the objects of a run's category in a photo with a pretrained torchvision detector.

``nvsm predict --detect`` and ``run.predict(photo, box="detect")`` use it to give every object found
its own box (and then its own pose) instead of asking the user for boxes.

**Detectors** (:data:`DETECTORS`, a registry of torchvision's COCO detection models by their torchvision
names; default :data:`DEFAULT_DETECTOR`). Their weights are torchvision's own COCO weights: a file
named as torchvision names it (e.g. ``fasterrcnn_mobilenet_v3_large_fpn-fb6a3cc7.pth``) in the torch
hub cache (``$TORCH_HOME/hub/checkpoints``, by default ``~/.cache/torch/hub/checkpoints``), downloaded
there on first use from the URL torchvision gives (:func:`weights_url`) and checked against the hash
in its name. ``DetectConfig.detector_weights`` names an offline copy instead. Without either (no
internet) :func:`load_detector` raises :class:`DetectorWeightsError`, one line that says where to get
them or to give the box by hand. A download waits at most :data:`nvsm.io.DOWNLOAD_TIMEOUT` seconds for the
server (to connect, and for each read): behind a firewall that drops packets it gives up instead of
hanging (:func:`nvsm.io.download_timeout`). Weights are loaded without running code from the file
(:func:`nvsm.io.load_checkpoint`, ``torch.load(weights_only=True)``).

**Classes** (:data:`COCO_CLASSES`): a detection counts for a run whose category is listed when its
COCO class is one of the category's. COCO has no class for some PASCAL3D+ categories; those runs
cannot use a detector.

**Boxes** are photo pixels ``(x0, y0, x1, y1)`` (the continuous coordinates of :mod:`nvsm.geometry`),
the same as the boxes users give; detections of several classes of one category on the same object
(a pickup found as both ``car`` and ``truck``) are merged by class-agnostic non-maximum suppression
(IoU above :data:`MERGE_IOU`), the higher score kept.
"""

from __future__ import annotations

import logging
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from nvsm.configs.detect import DEFAULT_DETECTOR, DETECTORS, DetectConfig  # noqa: F401  (re-exported)
from nvsm.io import load_checkpoint
from nvsm.io.downloads import DOWNLOAD_TIMEOUT, download_timeout, is_timeout  # noqa: F401  (re-exported)

log = logging.getLogger(__name__)

COCO_CLASSES: dict[str, tuple[str, ...]] = {
    "car": ("car", "truck"),  # COCO's trucks include the pickups and vans PASCAL3D+ and KITTI call cars
    "bus": ("bus",),
    "aeroplane": ("airplane",),
    "boat": ("boat",),
    "bicycle": ("bicycle",),
    "motorbike": ("motorcycle",),
    "train": ("train",),
    "bottle": ("bottle",),
    "chair": ("chair",),
    "sofa": ("couch",),
    "diningtable": ("dining table",),
    "tvmonitor": ("tv",),
}
"""The COCO classes whose detections count as objects of each nvsm (PASCAL3D+) category."""

MERGE_IOU = 0.7
"""Detections overlapping more than this (intersection over union) are one object."""


@dataclass
class Detection:
    """One object found: ``box`` ``(x0, y0, x1, y1)`` photo pixels, the detector's ``score`` in
    [0, 1] and its COCO class ``label``."""

    box: tuple[float, float, float, float]
    score: float
    label: str


class DetectorWeightsError(ValueError):
    """The detector's weights cannot be had (not cached, no download, or a bad file)."""


def weights_url(name: str) -> str:
    """The URL of torchvision's COCO weights for the detector ``name``."""
    from torchvision.models import get_model_weights

    return get_model_weights(name).DEFAULT.url


def coco_categories(name: str) -> list[str]:
    """The detector's class names by label index (torchvision's COCO list, ``__background__`` first)."""
    from torchvision.models import get_model_weights

    return list(get_model_weights(name).DEFAULT.meta["categories"])


def cached_weights_path(name: str) -> Path:
    """Where torch's hub cache keeps the detector's downloaded weights (present or not)."""
    url = weights_url(name)
    return Path(torch.hub.get_dir()) / "checkpoints" / url.rsplit("/", 1)[-1]


def download_weights(url: str, path: Path, timeout: float | None = None) -> None:
    """Download ``url`` to ``path``, checking the hash prefix in the file name (as torch.hub does),
    waiting at most ``timeout`` seconds (``None``: :data:`nvsm.io.DOWNLOAD_TIMEOUT`) for the server to
    connect or send (:func:`nvsm.io.download_timeout`).

    Raises:
        OSError: no connection, or the server stalled (``TimeoutError``, its message names the timeout).
        RuntimeError: the file's hash does not match its name.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    found = re.search(r"-([a-f0-9]+)\.", path.name)
    log.info("downloading the detector's weights from %s to %s", url, path)
    with download_timeout(timeout) as seconds:
        try:
            torch.hub.download_url_to_file(url, str(path), hash_prefix=found.group(1) if found else None, progress=True)
        except OSError as exc:
            if not is_timeout(exc):
                raise
            raise TimeoutError(f"no answer from the server in {seconds:g} s") from exc


def weights_file(config: DetectConfig) -> Path:
    """The weights file to load: ``config.detector_weights``, or torchvision's in the hub cache
    (downloaded there first when missing).

    Raises:
        DetectorWeightsError: the given file does not exist, or the download failed or stalled for
            :data:`nvsm.io.DOWNLOAD_TIMEOUT` seconds (one line saying where to get the weights or to give
            the box by hand).
    """
    if config.detector_weights is not None:
        p = Path(config.detector_weights)
        if not p.is_file():
            raise DetectorWeightsError(f"--detector-weights {p}: no such file")
        return p
    path = cached_weights_path(config.detector)
    if path.is_file():
        return path
    url = weights_url(config.detector)
    try:
        download_weights(url, path)
    except (OSError, RuntimeError, ValueError) as exc:  # URLError is an OSError; a bad hash a RuntimeError
        reason = " ".join(str(exc).split())[:160] or type(exc).__name__
        raise DetectorWeightsError(
            f"detector {config.detector}: no weights ({reason}); download {url} to {path} "
            f"(or anywhere, and pass --detector-weights FILE), or give the object's box with --box"
        ) from None
    return path


def build_detector(config: DetectConfig, weights: bool = True) -> torch.nn.Module:
    """The detector in eval mode, with the weights of :func:`weights_file` (``weights=False``:
    randomly initialised, for tests), keeping detections scoring at least ``config.min_score``.

    Raises:
        DetectorWeightsError: as :func:`weights_file`; a file that is not this detector's weights.
    """
    from torchvision.models import get_model_builder

    path = weights_file(config) if weights else None
    model = get_model_builder(config.detector)(weights=None, weights_backbone=None, num_classes=91)
    if path is not None:
        state = load_checkpoint(path, what="detector weights")
        try:
            model.load_state_dict(state)
        except RuntimeError as exc:
            first = str(exc).strip().splitlines()[0][:200]
            raise DetectorWeightsError(f"{path}: not the weights of {config.detector} ({first})") from None
    heads = getattr(model, "roi_heads", model)  # Faster R-CNN keeps its threshold in its box head
    heads.score_thresh = min(float(heads.score_thresh), config.min_score)
    return model.eval()


class Detector:
    """Finds the objects of ``category`` in photos (:meth:`__call__`); the network is built and its
    weights loaded on first use (or by :meth:`load`).

    Raises:
        ValueError: a category without COCO classes (:data:`COCO_CLASSES`).
    """

    def __init__(self, config: DetectConfig | None = None, category: str = "car", weights: bool = True):
        self.config = config or DetectConfig()
        if category not in COCO_CLASSES:
            raise ValueError(
                f"category {category!r}: no COCO class to detect it by (known: {', '.join(COCO_CLASSES)}); "
                "give the object's box instead"
            )
        self.category = category
        self.weights = weights
        names = coco_categories(self.config.detector)
        self.labels = {i: n for i, n in enumerate(names) if n in COCO_CLASSES[category]}
        self._model: torch.nn.Module | None = None

    def __repr__(self) -> str:
        return f"Detector({self.config.detector!r}, category={self.category!r}, min_score={self.config.min_score})"

    def load(self) -> Detector:
        """Build the network and load its weights now (errors before any photo is read)."""
        if self._model is None:
            self._model = build_detector(self.config, self.weights)
        return self

    @torch.no_grad()
    def __call__(self, image: Any, min_side: float = 0.0) -> list[Detection]:
        """The objects found in ``image`` (an RGB ``PIL.Image``), best score first: at most
        ``max_objects``, each scoring at least ``min_score``, boxes clipped to the photo and with a
        shorter side of at least ``min_side`` pixels."""
        self.load()
        x = torch.from_numpy(np.asarray(image.convert("RGB"), dtype=np.float32) / 255.0).permute(2, 0, 1)
        out = self._model([x])[0]  # type: ignore[misc]
        return self.select(out["boxes"], out["scores"], out["labels"], image.size, min_side)

    def select(
        self, boxes: torch.Tensor, scores: torch.Tensor, labels: torch.Tensor, size: tuple[int, int], min_side: float
    ) -> list[Detection]:
        """Keep the detector's raw output ``boxes (N, 4)``, ``scores (N,)``, ``labels (N,)`` of the
        category's classes, as :meth:`__call__` says (``size = (W, H)``)."""
        from torchvision.ops import nms

        w, h = size
        keep = torch.tensor([int(v) in self.labels for v in labels], dtype=torch.bool)
        keep &= scores >= self.config.min_score
        boxes, scores, labels = boxes[keep].float(), scores[keep].float(), labels[keep]
        boxes = torch.minimum(boxes.clamp(min=0), torch.tensor([w, h, w, h], dtype=boxes.dtype))
        side = torch.minimum(boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1])
        big = side >= max(min_side, 1e-6)
        boxes, scores, labels = boxes[big], scores[big], labels[big]
        order = nms(boxes, scores, MERGE_IOU)[: self.config.max_objects]  # sorted by score, best first
        return [
            Detection(tuple(float(v) for v in boxes[i].tolist()), float(scores[i]), self.labels[int(labels[i])])  # type: ignore[arg-type]
            for i in order.tolist()
        ]


def check_detect_options(args: Any) -> DetectConfig | None:
    """The :class:`DetectConfig` of an ``nvsm predict`` namespace with ``--detect`` (``None``
    without it), from the options :func:`nvsm.settings.add_arguments` added.

    Raises:
        ValueError: a detection option without ``--detect``, or ``--detect`` with ``--box``/``--boxes``.
    """
    from nvsm.settings import given_options

    opts = given_options(args).get("detection", {})
    if not args.detect:
        if opts:
            raise ValueError(f"--{next(iter(opts)).replace('_', '-')}: only with --detect")
        return None
    if args.box or args.boxes:
        raise ValueError("--detect finds the boxes: give --detect or --box/--boxes, not both")
    return DetectConfig(**opts)
