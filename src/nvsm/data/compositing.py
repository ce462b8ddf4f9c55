"""Putting a rendered vehicle into a picture for ``nvsm data synth``: body colour jitter, compositing on a
background, and the occluders of OccludedPASCAL3D+'s levels (:data:`OCCLUSION_RANGES`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from PIL import Image

from nvsm.data.backgrounds import Background, random_crop

OCCLUSION_RANGES: dict[int, tuple[float, float]] = {0: (0.0, 0.0), 1: (0.2, 0.4), 2: (0.4, 0.6), 3: (0.6, 0.8)}


def jitter_body_colour(rgba: np.ndarray, amount: float, rng: np.random.Generator) -> np.ndarray:
    """Premultiplied ``(H, W, 4)`` render with its hue rotated by ``U(-amount, amount)`` of the circle
    and its saturation scaled by ``U(1 - amount, 1 + amount)`` (alpha and brightness kept)."""
    if amount <= 0:
        return rgba
    a = rgba[..., 3:4].astype(np.float32) / 255.0
    rgb = np.where(a > 0, rgba[..., :3].astype(np.float32) / np.maximum(a, 1e-6), 0.0)
    hsv = np.asarray(Image.fromarray(np.clip(np.rint(rgb), 0, 255).astype(np.uint8)).convert("HSV"), dtype=np.float32)
    hsv[..., 0] = np.mod(hsv[..., 0] + 255.0 * rng.uniform(-amount, amount), 255.0)
    hsv[..., 1] = np.clip(hsv[..., 1] * rng.uniform(1 - amount, 1 + amount), 0, 255)
    out = np.asarray(Image.fromarray(np.rint(hsv).astype(np.uint8), "HSV").convert("RGB"), dtype=np.float32) * a
    return np.concatenate([np.clip(np.rint(out), 0, 255).astype(np.uint8), rgba[..., 3:4]], axis=-1)


def composite(rgba: np.ndarray, background: np.ndarray) -> np.ndarray:
    """Premultiplied ``rgba`` over an ``(H, W, 3)`` background."""
    a = rgba[..., 3:4].astype(np.float32) / 255.0
    out = rgba[..., :3].astype(np.float32) + (1.0 - a) * background.astype(np.float32)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def _ellipse_mask(h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w]
    cy, cx = h / 2, w / 2
    ang = rng.uniform(0, math.pi)
    x, y = xx - cx, yy - cy
    xr, yr = x * math.cos(ang) + y * math.sin(ang), -x * math.sin(ang) + y * math.cos(ang)
    return (xr / (w / 2)) ** 2 + (yr / (h / 2)) ** 2 <= 1.0


def occlude(
    image: np.ndarray,
    object_mask: np.ndarray,
    level: int,
    rng: np.random.Generator,
    cutouts: Sequence[np.ndarray],
    textures: Sequence[Background],
    max_tries: int = 200,
) -> tuple[np.ndarray, float, np.ndarray]:
    """Paste occluders until the covered fraction of ``object_mask`` lies in the level's range.

    Args:
        image: ``(H, W, 3)`` uint8 composited image.
        object_mask: ``(H, W)`` bool, the object's visible pixels before occlusion.
        level: 1, 2 or 3 (:data:`OCCLUSION_RANGES`).
        cutouts: premultiplied RGBA renders of other vehicles, used as occluders.
        textures: photos from which elliptic texture patches are cut.

    Returns:
        ``(occluded image, covered fraction, occluder mask)``.

    Raises:
        RuntimeError: no arrangement reached the range within ``max_tries`` attempts.
    """
    lo, hi = OCCLUSION_RANGES[level]
    h, w = object_mask.shape
    area = object_mask.sum()
    ys, xs = np.nonzero(object_mask)
    if area == 0:
        raise RuntimeError("object not visible: cannot occlude")
    y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
    bh, bw = y1 - y0, x1 - x0
    for _ in range(max_tries):
        out = image.astype(np.float32).copy()
        occ = np.zeros((h, w), bool)
        for _k in range(8):
            # an occluder sized relative to the object box, centred inside it
            sh = int(np.clip(rng.uniform(0.3, 0.9) * bh, 4, h))
            sw = int(np.clip(rng.uniform(0.2, 0.6) * bw, 4, w))
            cy = int(rng.uniform(y0, y1))
            cx = int(rng.uniform(x0, x1))
            top, left = cy - sh // 2, cx - sw // 2
            if cutouts and rng.random() < 0.5:
                c = cutouts[int(rng.integers(len(cutouts)))]
                patch = np.asarray(Image.fromarray(c).resize((sw, sh), Image.Resampling.BILINEAR))
                alpha = patch[..., 3].astype(np.float32) / 255.0
                rgb = patch[..., :3].astype(np.float32)  # premultiplied
                m = alpha > 0.5
            else:
                t = textures[int(rng.integers(len(textures)))]
                rgb = random_crop(t, (sh, sw), rng).astype(np.float32)
                m = _ellipse_mask(sh, sw, rng)
                alpha = m.astype(np.float32)
                rgb = rgb * alpha[..., None]
            # clip the patch to the image
            ty0, tx0 = max(0, top), max(0, left)
            ty1, tx1 = min(h, top + sh), min(w, left + sw)
            if ty1 <= ty0 or tx1 <= tx0:
                continue
            py0, px0 = ty0 - top, tx0 - left
            sl = (slice(ty0, ty1), slice(tx0, tx1))
            ps = (slice(py0, py0 + ty1 - ty0), slice(px0, px0 + tx1 - tx0))
            a = alpha[ps][..., None]
            out[sl] = rgb[ps] + (1 - a) * out[sl]
            occ[sl] |= m[ps]
            frac = float((occ & object_mask).sum() / area)
            if frac > hi:
                break
            if frac >= lo:
                return np.clip(np.rint(out), 0, 255).astype(np.uint8), frac, occ
    raise RuntimeError(f"could not reach occlusion level {level} ({lo:.0%}-{hi:.0%}) in {max_tries} tries")
