"""The texture atlas (step 5 of :func:`nvsm.data.assets.load_instance`): every part's texture or
material colour is baked into one RGBA image, so that a mesh has one texture (:func:`bake_atlas`)."""

from __future__ import annotations

import dataclasses
import logging
import math
from typing import Any

import numpy as np
from PIL import Image

from nvsm.data.asset_types import AssetError, Part

logger = logging.getLogger(__name__)


@dataclasses.dataclass
class _Rect:
    """Atlas space for one texture (tiled over its UV range) or one flat colour."""

    pixels: np.ndarray  # (h, w, 4) uint8, without padding
    u0: int = 0
    v0: int = 0
    tiles_u: int = 1
    tiles_v: int = 1
    flat: bool = False
    x: int = 0
    y: int = 0


_PAD = 2
_MAX_TILES = 64


def bake_atlas(
    parts: list[Part], max_texture_size: int, max_atlas_size: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, Image.Image]:
    """Concatenate the parts into one mesh whose UVs point into one RGBA atlas.

    A textured part keeps its UVs; a texture repeated over a UV range of several units
    (AC3D textures repeat) is laid out that many times in the atlas, shrunk to fit
    ``max_texture_size``. Flat-coloured parts, and textures repeated more than
    ``_MAX_TILES`` times, get a small patch of one colour. Material colours multiply
    the texture, as in FlightGear and TORCS.
    """
    groups: dict[tuple[Any, ...], list[int]] = {}
    for i, part in enumerate(parts):
        colour = tuple(round(c, 3) for c in part.colour)
        if part.image is not None and part.uv is not None:
            groups.setdefault(("tex", part.image_key, colour), []).append(i)
        elif part.image is not None:
            groups.setdefault(("mean", part.image_key, colour), []).append(i)
        else:
            groups.setdefault(("flat", colour), []).append(i)

    rects: dict[tuple[Any, ...], _Rect] = {}
    scale = 1.0
    for _attempt in range(8):
        for key, members in groups.items():
            rects[key] = _make_rect(key, [parts[i] for i in members], max(4, int(max_texture_size * scale)))
        width, height = _pack(list(rects.values()))
        if max(width, height) <= max_atlas_size:
            break
        scale *= 0.7 * max_atlas_size / max(width, height)
    else:  # pragma: no cover - only for absurd inputs
        raise AssetError(f"cannot fit {len(rects)} textures into a {max_atlas_size} atlas")

    atlas = np.zeros((height, width, 4), dtype=np.uint8)
    for rect in rects.values():
        padded = np.pad(rect.pixels, ((_PAD, _PAD), (_PAD, _PAD), (0, 0)), mode="edge")
        atlas[rect.y : rect.y + padded.shape[0], rect.x : rect.x + padded.shape[1]] = padded

    vertices, faces, uvs = [], [], []
    offset = 0
    for key, members in groups.items():
        rect = rects[key]
        h, w = rect.pixels.shape[:2]
        for i in members:
            part = parts[i]
            n = len(part.vertices)
            if rect.flat:
                px = np.full(n, rect.x + _PAD + w / 2)
                py = np.full(n, rect.y + _PAD + h / 2)
            else:
                assert part.uv is not None
                su = np.clip((part.uv[:, 0] - rect.u0) / rect.tiles_u, 0.0, 1.0)
                sv = np.clip((part.uv[:, 1] - rect.v0) / rect.tiles_v, 0.0, 1.0)
                px = rect.x + _PAD + su * w
                py = rect.y + _PAD + (1.0 - sv) * h
            uvs.append(np.stack([px / width, 1.0 - py / height], axis=1))
            vertices.append(part.vertices)
            faces.append(part.faces + offset)
            offset += n
    return (np.concatenate(vertices), np.concatenate(faces), np.concatenate(uvs), Image.fromarray(atlas, "RGBA"))


def _make_rect(key: tuple[Any, ...], members: list[Part], max_size: int) -> _Rect:
    colour = np.asarray(key[-1], dtype=np.float64)
    if key[0] == "flat":
        return _Rect(_colour_patch(colour), flat=True)
    image = members[0].image
    assert image is not None
    if key[0] == "mean":
        return _Rect(_colour_patch(_mean_colour(image) * colour), flat=True)
    uv = np.concatenate([p.uv for p in members if p.uv is not None])
    eps = 1e-3
    u0, v0 = np.floor(uv.min(axis=0) + eps).astype(int)
    u1, v1 = np.ceil(uv.max(axis=0) - eps).astype(int)
    tiles_u, tiles_v = max(1, int(u1 - u0)), max(1, int(v1 - v0))
    if tiles_u > _MAX_TILES or tiles_v > _MAX_TILES:
        logger.debug("texture %s repeats %dx%d times; using its mean colour", members[0].image_key, tiles_u, tiles_v)
        return _Rect(_colour_patch(_mean_colour(image) * colour), flat=True)
    w, h = image.size
    shrink = min(1.0, max_size / (w * tiles_u), max_size / (h * tiles_v))
    tile = (
        image
        if shrink >= 1.0
        else image.resize((max(1, round(w * shrink)), max(1, round(h * shrink))), Image.Resampling.BOX)
    )
    pixels = np.asarray(tile, dtype=np.float64)
    pixels[..., :3] *= colour
    pixels = np.tile(np.clip(pixels + 0.5, 0, 255).astype(np.uint8), (tiles_v, tiles_u, 1))
    return _Rect(pixels, u0=int(u0), v0=int(v0), tiles_u=tiles_u, tiles_v=tiles_v)


def _colour_patch(rgb: np.ndarray) -> np.ndarray:
    patch = np.empty((4, 4, 4), dtype=np.uint8)
    patch[..., :3] = np.clip(np.asarray(rgb) * 255 + 0.5, 0, 255).astype(np.uint8)
    patch[..., 3] = 255
    return patch


def _mean_colour(image: Image.Image) -> np.ndarray:
    pixels = np.asarray(image.convert("RGBA").resize((16, 16), Image.Resampling.BOX), dtype=np.float64)
    alpha = pixels[..., 3:] / 255.0
    return (pixels[..., :3] * alpha).sum(axis=(0, 1)) / max(alpha.sum(), 1e-6) / 255.0


def _pack(rects: list[_Rect]) -> tuple[int, int]:
    """Shelf packing, tallest first; sets ``x``/``y`` and returns the atlas size."""
    sizes = [(r.pixels.shape[1] + 2 * _PAD, r.pixels.shape[0] + 2 * _PAD) for r in rects]
    area = sum(w * h for w, h in sizes)
    width = max(max(w for w, _ in sizes), math.ceil(math.sqrt(area * 1.15)))
    x = y = shelf = 0
    for i in sorted(range(len(rects)), key=lambda j: -sizes[j][1]):
        w, h = sizes[i]
        if x + w > width:
            x, y, shelf = 0, y + shelf, 0
        rects[i].x, rects[i].y = x, y
        x += w
        shelf = max(shelf, h)
    return width, y + shelf


# ------------------------------------------------------------------------------- cache
