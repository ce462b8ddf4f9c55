"""NeMo's crop normalisation: an object rescaled to distance 5 seen with focal 3000 px, centred on its
principal point, sub-pixel exact (:mod:`nvsm.geometry`, "Crop normalisation").
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from nvsm.geometry.camera import CANONICAL_FOCAL
from nvsm.geometry.poses import CANONICAL_DISTANCE


def normalisation_scale(
    distance: float, focal: float, target_distance: float = CANONICAL_DISTANCE, target_focal: float = CANONICAL_FOCAL
) -> float:
    """Resize factor that makes an object at ``distance`` seen with ``focal`` px look as if it were
    at ``target_distance`` with ``target_focal`` px (NeMo: ``d / 5`` when ``focal = 3000``)."""
    if not (distance > 0 and focal > 0):
        raise ValueError(f"distance and focal must be positive, got distance={distance}, focal={focal}")
    return (target_focal / target_distance) * distance / focal


@dataclass
class CropInfo:
    """How a normalised crop relates to its source image.

    ``crop_uv = (source_uv - principal_src) * scale + (W_out / 2, H_out / 2)``.
    """

    scale: float
    principal_src: tuple[float, float]
    out_size: tuple[int, int]
    bbox: tuple[float, float, float, float] | None = None
    """Object box ``(x0, y0, x1, y1)`` in crop pixels (not clipped), if a source box was given."""

    def to_crop(self, uv: np.ndarray) -> np.ndarray:
        """Map source-image pixel coordinates ``(..., 2)`` into the crop."""
        h, w = self.out_size
        return (np.asarray(uv, dtype=np.float64) - np.asarray(self.principal_src)) * self.scale + np.array(
            [w / 2, h / 2]
        )

    def to_source(self, uv: np.ndarray) -> np.ndarray:
        """Map crop pixel coordinates ``(..., 2)`` back into the source image."""
        h, w = self.out_size
        return (np.asarray(uv, dtype=np.float64) - np.array([w / 2, h / 2])) / self.scale + np.asarray(
            self.principal_src
        )


def normalise_crop(
    image,
    principal: tuple[float, float],
    distance: float,
    focal: float,
    out_size: tuple[int, int],
    bbox: tuple[float, float, float, float] | None = None,
    *,
    out_scale: float = 1.0,
):
    """NeMo's crop normalisation, with sub-pixel exactness.

    The image is rescaled by ``r = normalisation_scale(distance, focal) * out_scale`` and cropped to
    ``out_size`` so that the principal point lands exactly on the crop centre ``(W/2, H/2)``; areas
    outside the source are zero (black). The object then appears at distance
    :data:`CANONICAL_DISTANCE` seen with focal ``CANONICAL_FOCAL * out_scale``; its angles are unchanged.

    Args:
        image: a ``PIL.Image``.
        principal: ``(px, py)`` in source pixels (the projection of the object origin).
        distance, focal: the source annotation (``focal`` in pixels, i.e. PASCAL's ``focal * viewport``).
        out_size: ``(H, W)`` of the crop.
        bbox: optional object box ``(x0, y0, x1, y1)`` in source pixels.
        out_scale: extra down-scaling for CPU work (the crop's camera then has focal ``3000 * out_scale``).

    Returns:
        ``(crop, info)``: the crop as a ``PIL.Image`` and a :class:`CropInfo`.
    """
    from PIL import Image

    r = normalisation_scale(distance, focal) * out_scale
    h_out, w_out = int(out_size[0]), int(out_size[1])
    src = image
    k = 1
    if r < 0.5:  # pre-reduce by an integer factor so the resampling below does not alias
        k = int(math.floor(1.0 / r))
        if k > 1:
            src = image.reduce(k)
    r_eff = r * k  # scale from the (possibly reduced) source
    px, py = principal[0] / k, principal[1] / k
    # output pixel centre x_o + 0.5 maps to source x_s = (x_o + 0.5 - W/2) / r_eff + px.
    a = 1.0 / r_eff
    hw, hh = (w_out / 2.0) * a, (h_out / 2.0) * a  # half the crop's extent in source pixels
    # Cut the source window the crop samples, with a 2-pixel margin, at integer offsets: PIL fills
    # what lies outside the image with zeros, so samples near an edge blend with black as in a larger
    # black image (PIL's transform alone clamps to the edge pixel), and the arithmetic below only sees
    # the principal point relative to the window: content moved by whole pixels (multiples of k after a
    # reduction) gives the same crop to the bit when the principal point is a multiple of 1/2.
    x_lo = math.floor(px) - math.ceil(hw) - 2
    y_lo = math.floor(py) - math.ceil(hh) - 2
    x_hi = math.floor(px) + math.ceil(hw) + 3
    y_hi = math.floor(py) + math.ceil(hh) + 3
    window = src.crop((x_lo, y_lo, x_hi, y_hi))
    c = (px - x_lo) - hw
    f = (py - y_lo) - hh
    # PIL samples the source at (a*(x+0.5) + c) for output pixel x (pixel-centre convention)
    crop = window.transform(
        (w_out, h_out), Image.Transform.AFFINE, (a, 0.0, c, 0.0, a, f), resample=Image.Resampling.BILINEAR, fillcolor=0
    )
    info = CropInfo(scale=r, principal_src=(float(principal[0]), float(principal[1])), out_size=(h_out, w_out))
    if bbox is not None:
        lo = info.to_crop(np.array(bbox[:2]))
        hi = info.to_crop(np.array(bbox[2:]))
        info.bbox = (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))
    return crop, info
