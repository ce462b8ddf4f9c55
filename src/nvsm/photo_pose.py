"""One object in one photograph: the checked inputs (image, box, focal), the normalised crop prepared for a
model (:class:`PreparedCrop`) and the pose found, in the photo's camera frame (:class:`PosePrediction`).

How a box becomes a crop and what the angles mean: :mod:`nvsm.api`. Every name here is importable from
``nvsm.api`` too.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from nvsm.data.format import open_photo
from nvsm.data.photos import clip_box
from nvsm.geometry import (
    CANONICAL_DISTANCE,
    CV_FROM_PASCAL_CAMERA,
    Camera,
    pixel_ray,
    viewpoint_to_camera_rotation,
)

MIN_BOX_SIDE = 8.0
"""Boxes (or whole images) whose shorter side is below this many pixels are refused."""


Box = tuple[float, float, float, float]


@dataclass
class PosePrediction:
    """The pose of one object in one photo.

    Attributes:
        azimuth, elevation, theta: radians, PASCAL3D+'s viewpoint relative to the ray through the box
            centre (azimuth in ``[0, 2 pi)``).
        distance: camera centre to object centre in object units, in the photo (proportional to ``focal``).
        confidence: the render-and-compare score ``1 - loss`` (higher is better; not a probability).
        failed: the refinement produced NaN and the best initial pose was kept.
        rotation: ``(3, 3)`` object-to-camera rotation in the photo's camera frame, PASCAL3D+ camera
            axes (``x`` right, ``y`` up, looking along ``-z``).
        box: the box used, ``(x0, y0, x1, y1)`` photo pixels.
        focal: the photo's focal length used, pixels.
        image_size: ``(H, W)`` of the photo.
        crop_distance: the refined distance in the normalised crop (5 = as the box size predicted).
        crop_scale: crop pixels per photo pixel.
        score, label: the detector's score and COCO class when a detector found the box
            (``box="detect"``, :mod:`nvsm.detect`); ``None`` otherwise.
    """

    azimuth: float
    elevation: float
    theta: float
    distance: float
    confidence: float
    failed: bool
    rotation: np.ndarray = field(repr=False)
    box: Box
    focal: float
    image_size: tuple[int, int]
    crop_distance: float
    crop_scale: float
    score: float | None = None
    label: str | None = None

    @property
    def camera(self) -> Camera:
        """The photo's camera: ``focal``, principal point at the image centre."""
        return Camera(self.focal, self.image_size)

    @property
    def ray(self) -> np.ndarray:
        """``(3,)`` unit ray through the box centre, PASCAL3D+ camera axes."""
        x0, y0, x1, y1 = self.box
        r = pixel_ray([(x0 + x1) / 2, (y0 + y1) / 2], self.camera).numpy()
        return r / np.linalg.norm(r)

    @property
    def translation(self) -> np.ndarray:
        """``(3,)`` the object centre in the photo's camera frame (PASCAL3D+ axes): ``distance * ray``."""
        return self.distance * self.ray

    @property
    def rotation_opencv(self) -> np.ndarray:
        """``(3, 3)`` the rotation in OpenCV's camera axes (``x`` right, ``y`` down, ``z`` forward)."""
        return CV_FROM_PASCAL_CAMERA @ self.rotation

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready record (angles in degrees, as reports are; rotation as nested lists)."""
        return {
            "azimuth_deg": math.degrees(self.azimuth),
            "elevation_deg": math.degrees(self.elevation),
            "theta_deg": math.degrees(self.theta),
            "distance": self.distance,
            "confidence": self.confidence,
            "failed": self.failed,
            "box": list(self.box),
            "focal": self.focal,
            "image_size": list(self.image_size),
            "rotation": np.asarray(self.rotation).tolist(),
            "crop_distance": self.crop_distance,
            **({} if self.score is None else {"detector_score": self.score, "detector_label": self.label}),
        }


def as_pil(image) -> Any:
    """A PIL image, an ``(H, W, 3)`` (or ``(H, W)``) uint8 array, or a path -> an RGB ``PIL.Image``.

    A file is turned upright as its EXIF ``Orientation`` tag says (as viewers show it, so boxes drawn
    in a viewer fit); a ``PIL.Image`` or an array is used as it is.

    Raises:
        ValueError: an array of another shape or dtype; an unreadable file (naming it; a
            decompression bomb, Pillow's ``DecompressionBombError``, is unreadable).
        TypeError: anything else.
    """
    from PIL import Image

    if isinstance(image, Image.Image):
        return image if image.mode == "RGB" else image.convert("RGB")
    if isinstance(image, (str, Path)):
        return open_photo(Path(image))
    if isinstance(image, np.ndarray):
        if image.dtype != np.uint8 or not (image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 3)):
            raise ValueError(f"image: expected an (H, W, 3) uint8 array, got {image.dtype} {image.shape}")
        return Image.fromarray(image).convert("RGB")
    raise TypeError(f"image: expected a PIL image, an (H, W, 3) uint8 array or a path, got {type(image).__name__}")


def check_box(box: Sequence[float] | None, size: tuple[int, int]) -> Box:
    """The box to crop for an image of ``size = (W, H)``: ``box`` checked and clipped to the image
    (:func:`nvsm.data.photos.clip_box`), or the whole image.

    Raises:
        ValueError: not 4 finite numbers, empty, no overlap with the image, or a shorter side (after
            clipping) under :data:`MIN_BOX_SIDE`.
    """
    w, h = size
    if box is None:
        b: Box = (0.0, 0.0, float(w), float(h))
        what = f"image: {w}x{h} pixels"
    else:
        try:
            vals = tuple(float(x) for x in box)
        except (TypeError, ValueError):
            raise ValueError(f"box: expected (x0, y0, x1, y1), got {box!r}") from None
        if len(vals) != 4 or not all(math.isfinite(x) for x in vals):
            raise ValueError(f"box: expected 4 finite numbers (x0, y0, x1, y1), got {box!r}")
        if not (vals[2] > vals[0] and vals[3] > vals[1]):
            raise ValueError(f"box {list(vals)}: needs x1 > x0 and y1 > y0")
        b, _ = clip_box(vals, w, h)  # type: ignore[arg-type]
        what = f"box {list(vals)}"
    if min(b[2] - b[0], b[3] - b[1]) < MIN_BOX_SIDE:
        raise ValueError(f"{what}: shorter side under {MIN_BOX_SIDE:g} pixels, too small to see a pose")
    return b


def _boxes_for(box, n: int) -> list:
    if box is None:
        return [None] * n
    seq = (list, tuple, np.ndarray)
    if isinstance(box, (list, tuple)) and len(box) == n and all(b is None or isinstance(b, seq) for b in box):
        return list(box)
    raise ValueError(f"box: with a list of {n} images give None or a list of {n} boxes (or None each), got {box!r}")


def _focals_for(focal, n: int) -> list:
    if focal is None or isinstance(focal, (int, float)):
        return [focal] * n
    if isinstance(focal, (list, tuple)) and len(focal) == n:
        return list(focal)
    raise ValueError(f"focal: with a list of {n} images give None, one number or a list of {n}, got {focal!r}")


@dataclass
class PreparedCrop:
    """A photo's normalised crop (:meth:`LoadedRun.prepare`) and what relates it to the photo.

    Attributes:
        crop: the ``PIL.Image`` crop, the model's crop size.
        info: its :class:`~nvsm.geometry.CropInfo` (photo <-> crop pixels).
        box, focal, image_size: as in :class:`PosePrediction`.
        distance: the object distance in the photo that the crop assumes (object units at ``focal``:
            ``distance_est`` of :func:`nvsm.data.photos.photo_crop`).
    """

    crop: Any
    info: Any
    box: Box
    focal: float
    distance: float
    image_size: tuple[int, int]

    def tensor(self) -> torch.Tensor:
        """``(3, H, W)`` float RGB in [0, 1]."""
        return torch.from_numpy(np.asarray(self.crop, dtype=np.float32) / 255.0).permute(2, 0, 1)

    def prediction(self, pose: torch.Tensor, confidence: float, failed: bool) -> PosePrediction:
        """The photo's :class:`PosePrediction` from a pose ``(4,)`` estimated in the crop."""
        p = torch.as_tensor(pose, dtype=torch.float64)
        x0, y0, x1, y1 = self.box
        ray = pixel_ray([(x0 + x1) / 2, (y0 + y1) / 2], Camera(self.focal, self.image_size))
        return PosePrediction(
            azimuth=float(p[0]),
            elevation=float(p[1]),
            theta=float(p[2]),
            distance=float(p[3]) * self.distance / CANONICAL_DISTANCE,
            confidence=confidence,
            failed=failed,
            rotation=viewpoint_to_camera_rotation(p[:3], ray).numpy(),
            box=self.box,
            focal=self.focal,
            image_size=self.image_size,
            crop_distance=float(p[3]),
            crop_scale=float(self.info.scale),
        )
