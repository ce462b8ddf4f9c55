"""Which detector ``nvsm predict --detect`` and ``nvsm serve`` use (:class:`DetectConfig`; torch-free,
as every module of :mod:`nvsm.configs`).

:class:`DetectConfig`, :data:`DETECTORS` and :data:`DEFAULT_DETECTOR` are also importable from
:mod:`nvsm.detect`, where the detectors run.
"""

from __future__ import annotations

from dataclasses import dataclass

from nvsm.settings import setting, validate

__all__ = ["DEFAULT_DETECTOR", "DETECTORS", "DetectConfig"]

DETECTORS: dict[str, str] = {
    "fasterrcnn_mobilenet_v3_large_fpn": "Faster R-CNN, MobileNetV3-Large FPN (19 M parameters, COCO box mAP 32.8)",
    "fasterrcnn_mobilenet_v3_large_320_fpn": "the same at 320 pixels (faster, COCO box mAP 22.8)",
    "fasterrcnn_resnet50_fpn_v2": "Faster R-CNN, ResNet-50 FPN v2 (44 M parameters, COCO box mAP 46.7)",
    "retinanet_resnet50_fpn_v2": "RetinaNet, ResNet-50 FPN v2 (38 M parameters, COCO box mAP 41.5)",
    "fcos_resnet50_fpn": "FCOS, ResNet-50 FPN (32 M parameters, COCO box mAP 39.2)",
    "ssdlite320_mobilenet_v3_large": "SSDlite 320, MobileNetV3-Large (3.4 M parameters, COCO box mAP 21.3)",
}
"""The detectors by torchvision model name (torchvision's COCO weights; figures from torchvision's docs)."""

DEFAULT_DETECTOR = "fasterrcnn_mobilenet_v3_large_fpn"
"""Faster R-CNN on MobileNetV3 at full resolution: quick on a CPU, good for objects that fill part of a photo."""


@dataclass
class DetectConfig:
    """Which detector finds the objects, and which of its detections are kept."""

    detector: str = setting(
        DEFAULT_DETECTOR,
        "torchvision COCO detector that finds the objects",
        section="detection",
        choices=tuple(DETECTORS),
    )
    min_score: float = setting(0.5, "keep detections scoring at least this", section="detection", low=0.0, high=1.0)
    max_objects: int = setting(10, "at most this many objects a photo (the best-scoring)", section="detection", low=1)
    detector_weights: str | None = setting(
        None, "the detector's weights file (a state_dict; default: torchvision's, downloaded)", section="detection"
    )

    def __post_init__(self) -> None:
        validate(self)
