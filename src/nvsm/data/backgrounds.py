"""Natural backgrounds for the rendered benchmark, from Debian packages and scikit-image.

Sources (all offline once installed):

* ``plasma-workspace-wallpapers``: ``/usr/share/wallpapers/<Name>/contents/images/*`` (one image per
  wallpaper: the largest resolution);
* ``mate-backgrounds``: ``/usr/share/backgrounds/mate/nature/*.jpg`` (nature photos);
* scikit-image's bundled sample photos and textures (``skimage.data``: astronaut, coffee, chelsea,
  rocket, brick, grass, gravel, ...), when scikit-image is installed.

Images are loaded once, shrunk to at most ``max_side`` pixels, and split deterministically into a
train pool and a test pool (so test images are composited on photos never seen in training).
Decoding and shrinking the ~70 photos takes 10-30 s on a laptop-class CPU, so :func:`load_backgrounds`
keeps the last result in memory (about 130 MB at ``max_side=1024``) and serves it again while the files
(paths, sizes, modification times), ``max_side`` and the scikit-image version are the same: a process
that builds several datasets (the test suite) decodes them once. The arrays are read-only.
"""

from __future__ import annotations

import hashlib
import logging
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

log = logging.getLogger(__name__)

APT_PACKAGES = ("plasma-workspace-wallpapers", "mate-backgrounds")
WALLPAPER_DIR = Path("/usr/share/wallpapers")
MATE_DIR = Path("/usr/share/backgrounds/mate")
SKIMAGE_PHOTOS = (
    "astronaut",
    "coffee",
    "chelsea",
    "rocket",
    "brick",
    "grass",
    "gravel",
    "colorwheel",
    "motorcycle_left",
    "hubble_deep_field",
    "immunohistochemistry",
    "retina",
    "cat",
    "logo",
)


@dataclass
class Background:
    name: str
    image: np.ndarray  # (H, W, 3) uint8


def _shrink(img: Image.Image, max_side: int) -> np.ndarray:
    img = img.convert("RGB")
    s = max(img.size)
    if s > max_side:
        img = img.resize(
            (max(1, round(img.width * max_side / s)), max(1, round(img.height * max_side / s))),
            Image.Resampling.LANCZOS,
        )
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


_CACHE: dict[tuple[Any, ...], list[Background]] = {}
_CACHE_LOCK = threading.Lock()


def _skimage_version() -> str | None:
    try:
        import skimage  # optional
    except ImportError:
        return None
    return str(getattr(skimage, "__version__", "unknown"))


def _cache_key(files: list[Path], max_side: int) -> tuple[Any, ...]:
    """What the backgrounds depend on: every file's path, size and modification time, ``max_side``
    and the scikit-image samples (their list and scikit-image's version)."""
    stats = []
    for p in files:
        try:
            st = p.stat()
            stats.append((str(p), st.st_size, st.st_mtime_ns))
        except OSError:
            stats.append((str(p), None, None))
    return (tuple(stats), int(max_side), SKIMAGE_PHOTOS, _skimage_version())


def load_backgrounds(max_side: int = 1024, cache: bool = True) -> list[Background]:
    """All available backgrounds (Debian photos and scikit-image samples), shrunk to ``max_side``.

    Args:
        max_side: the longest side of each image after shrinking (LANCZOS); smaller ones are kept.
        cache: serve the last result again (a new list of the same read-only arrays) while the
            files, their sizes and modification times, ``max_side`` and scikit-image are unchanged;
            ``False`` decodes everything again (and does not touch the cache).

    Returns:
        One :class:`Background` per photo (``image``: ``(H, W, 3)`` uint8, read-only), Debian photos
        first (sorted), then scikit-image's samples; a photo that cannot be read is skipped (logged).
    """
    files = find_background_files()
    if not cache:
        return _decode_backgrounds(files, max_side)
    key = _cache_key(files, max_side)
    with _CACHE_LOCK:
        hit = _CACHE.get(key)
        if hit is None:
            hit = _decode_backgrounds(files, max_side)
            _CACHE.clear()  # keep one result: the memory of one set of photos
            _CACHE[key] = hit
        else:
            log.debug("backgrounds: %d photos from the in-memory cache", len(hit))
    return [Background(b.name, b.image) for b in hit]


def clear_background_cache() -> None:
    """Forget the backgrounds :func:`load_backgrounds` keeps (frees their memory)."""
    with _CACHE_LOCK:
        _CACHE.clear()


def _decode_backgrounds(files: list[Path], max_side: int) -> list[Background]:
    """Decode and shrink ``files`` and the scikit-image samples (see :func:`load_backgrounds`)."""
    out = []
    for p in files:
        try:
            with Image.open(p) as im:
                out.append(
                    Background(
                        f"{p.parent.parent.parent.name if p.parent.name == 'images' else p.stem}", _shrink(im, max_side)
                    )
                )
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
    for b in out:
        b.image.setflags(write=False)  # shared by every caller of the cache
    return out


def split_backgrounds(
    backgrounds: list[Background], test_fraction: float = 0.25
) -> tuple[list[Background], list[Background]]:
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
