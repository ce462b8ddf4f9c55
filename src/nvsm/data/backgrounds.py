"""Natural backgrounds for the rendered benchmark, from Debian packages and scikit-image.

Sources (all offline once installed):

* ``plasma-workspace-wallpapers``: ``/usr/share/wallpapers/<Name>/contents/images/*`` (one image per
  wallpaper: the largest resolution);
* ``mate-backgrounds``: ``/usr/share/backgrounds/mate/nature/*.jpg`` (nature photos);
* scikit-image's bundled sample photos and textures (``skimage.data``: astronaut, coffee, chelsea,
  rocket, brick, grass, gravel, ...), when scikit-image is installed.

Images are loaded once, shrunk to at most ``max_side`` pixels, and split deterministically into a
train pool and a test pool (so test images are composited on photos never seen in training).
"""

from __future__ import annotations

import hashlib
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

log = logging.getLogger(__name__)

APT_PACKAGES = ("plasma-workspace-wallpapers", "mate-backgrounds")
WALLPAPER_DIR = Path("/usr/share/wallpapers")
MATE_DIR = Path("/usr/share/backgrounds/mate")
SKIMAGE_PHOTOS = ("astronaut", "coffee", "chelsea", "rocket", "brick", "grass", "gravel", "colorwheel", "motorcycle_left", "hubble_deep_field", "immunohistochemistry", "retina", "cat", "logo")


@dataclass
class Background:
    name: str
    image: np.ndarray  # (H, W, 3) uint8


def _shrink(img: Image.Image, max_side: int) -> np.ndarray:
    img = img.convert("RGB")
    s = max(img.size)
    if s > max_side:
        img = img.resize((max(1, round(img.width * max_side / s)), max(1, round(img.height * max_side / s))), Image.Resampling.LANCZOS)
    return np.asarray(img)


def find_background_files() -> list[Path]:
    """Background photo files installed by :data:`APT_PACKAGES` (sorted, one per wallpaper)."""
    files: list[Path] = []
    if WALLPAPER_DIR.is_dir():
        for d in sorted(WALLPAPER_DIR.iterdir()):
            imgs = sorted((d / "contents" / "images").glob("*.*")) if (d / "contents" / "images").is_dir() else []
            imgs = [p for p in imgs if p.suffix.lower() in (".jpg", ".jpeg", ".png")]
            if imgs:
                files.append(max(imgs, key=lambda p: p.stat().st_size))
    if MATE_DIR.is_dir():
        files += sorted(p for p in MATE_DIR.rglob("*") if p.suffix.lower() in (".jpg", ".jpeg", ".png"))
    return files


def load_backgrounds(max_side: int = 1024) -> list[Background]:
    """All available backgrounds (Debian photos and scikit-image samples), shrunk to ``max_side``."""
    out = []
    for p in find_background_files():
        try:
            with Image.open(p) as im:
                out.append(Background(f"{p.parent.parent.parent.name if p.parent.name == 'images' else p.stem}", _shrink(im, max_side)))
        except OSError as exc:
            log.warning("skipping background %s: %s", p, exc)
    try:
        import skimage.data as skd

        for name in SKIMAGE_PHOTOS:
            fn = getattr(skd, name, None)
            if fn is None:
                continue
            try:
                a = np.asarray(fn())
            except Exception:  # some samples need a download: skip them
                continue
            if a.ndim == 2:
                a = np.stack([a] * 3, -1)
            if a.dtype != np.uint8:
                a = (255 * (a.astype(np.float64) - a.min()) / max(1e-9, float(a.max() - a.min()))).astype(np.uint8)
            out.append(Background(f"skimage/{name}", _shrink(Image.fromarray(a[..., :3]), max_side)))
    except ImportError:
        log.info("scikit-image not installed: using only the Debian backgrounds")
    return out


def split_backgrounds(backgrounds: list[Background], test_fraction: float = 0.25) -> tuple[list[Background], list[Background]]:
    """Deterministic train/test split of the backgrounds by a hash of their names."""
    def h(b: Background) -> float:
        return int(hashlib.sha256(b.name.encode()).hexdigest()[:8], 16) / 0xFFFFFFFF

    test = [b for b in backgrounds if h(b) < test_fraction]
    train = [b for b in backgrounds if h(b) >= test_fraction]
    if not test or not train:  # tiny pools: share
        return backgrounds, backgrounds
    return train, test


def random_crop(bg: Background, size: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """A random crop of ``bg`` resized to ``size = (H, W)``, randomly flipped; ``(H, W, 3)`` uint8."""
    h, w = size
    ih, iw = bg.image.shape[:2]
    aspect = w / h
    # crop between 30% and 100% of the largest window of the right aspect ratio
    max_w = min(iw, ih * aspect)
    cw = max_w * rng.uniform(0.3, 1.0)
    ch = cw / aspect
    x0 = rng.uniform(0, iw - cw)
    y0 = rng.uniform(0, ih - ch)
    img = Image.fromarray(bg.image).resize((w, h), Image.Resampling.BILINEAR, box=(x0, y0, x0 + cw, y0 + ch))
    a = np.asarray(img)
    if rng.random() < 0.5:
        a = a[:, ::-1]
    return np.ascontiguousarray(a)
