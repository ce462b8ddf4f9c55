"""Renders that transfer to photographs: the randomisation options of ``nvsm data synth``.

Every option acts on what any model source gives (a :class:`~nvsm.data.asset_types.TexturedMesh`
and its render), is off by default (the benchmark stays byte-identical) and draws from its own
random stream, so that a build with one option on differs from the default build only in what
that option changes (same instances, poses, backgrounds otherwise):

* **Body paint** (:func:`body_texture`): the texture atlas is recoloured per image, on the body
  only. Texels kept as they are: the lamps (the exact colours of :mod:`nvsm.data.lamps`' strip),
  and dark texels (value below :data:`KEEP_DARK_BELOW`: glass, grille, tyres, shadowed trim, which
  the models' atlases draw dark), blended back in smoothly up to :data:`BODY_FROM`. The body gets,
  by share, a paint colour of real cars' frequencies (:data:`PAINTS`: white, black, grey, silver,
  blue, red, ...; the texture's shading kept as a luminance ratio), a hue/saturation/value jitter
  of its own livery, or a random two-colour procedural pattern.
* **Metallic-like highlight** (``SynthConfig.specular_max``): a Blinn-Phong highlight of strength
  ``U(0, specular_max)`` and shininess ``U(8, 64)`` in the shader (:func:`sample_specular`).
* **Lighting** (:func:`sample_wide_light`): light from anywhere on the camera's side (low sun,
  side light, from below the horizon a little), ambient ``U(0.1, 0.65)``, intensity ``U(0.55, 1.5)``.
* **Real backgrounds** (:class:`StreetBackgrounds`): crops of a folder of street photos; where a
  KITTI-style ``label_2/<frame>.txt`` sits beside the photos (``image_2/``), the crops never
  overlap a labelled box (every line: cars, pedestrians, ``DontCare``), so no real object is
  pasted behind the rendered one.
* **Elevation like street and web photos** (:func:`sample_elevation`, ``elevation_dist="street"``):
  ``STREET_SHARE`` (80%) uniform in 0-20 degrees, the rest uniform in 20-40 degrees.
* **Per-axis stretch** (:func:`sample_stretch`): the model's length, width and height each scaled
  by ``U(1 - s, 1 + s)`` about its centre (the canonical frame's origin) when it is rendered; the
  annotation's pose is unchanged (the object frame is stretched, not moved), each record stores
  its factors (``extra["stretch"]``), and the dataset's cuboid ranges cover the stretched shapes
  (:func:`stretched_point_sets`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from nvsm.configs.synth import ELEVATION_DISTS
from nvsm.data.asset_types import AssetError
from nvsm.data.backgrounds import Background
from nvsm.data.lamps import HEAD_RGB, TAIL_RGB

"""``normal``: the PASCAL3D+-like normal of ``SynthConfig.elevation_*`` (the benchmark);
``street``: see :func:`sample_elevation`."""
STREET_SHARE = 0.8
"""Share of ``street`` elevations uniform in 0-20 degrees (the rest: 20-40 degrees)."""
KEEP_DARK_BELOW = 0.22
"""Texels darker than this value (HSV V in 0-1) keep their colour: glass, grille, tyres."""
BODY_FROM = 0.34
"""Texels at least this bright are fully body; in between the recolouring fades in."""
PAINTS: tuple[tuple[tuple[int, int, int], float], ...] = (
    ((235, 236, 238), 0.25),  # white
    ((22, 23, 25), 0.19),  # black
    ((110, 113, 117), 0.16),  # grey
    ((175, 178, 182), 0.12),  # silver
    ((30, 60, 140), 0.09),  # blue
    ((160, 20, 24), 0.08),  # red
    ((120, 90, 60), 0.04),  # brown / beige
    ((30, 90, 50), 0.03),  # green
    ((220, 180, 30), 0.02),  # yellow
    ((210, 100, 20), 0.02),  # orange
)
"""Paint colours (sRGB) and their shares, roughly those of cars on the road."""


# ------------------------------------------------------------------------------------ body paint


def keep_mask(texture: np.ndarray) -> np.ndarray:
    """``(H, W)`` float32 in 0-1: how much of each atlas texel keeps its colour (1: lamps, dark
    texels; 0: body; a smooth ramp between :data:`KEEP_DARK_BELOW` and :data:`BODY_FROM`)."""
    rgb = texture[..., :3].astype(np.float32)
    value = rgb.max(-1) / 255.0
    keep = np.clip((BODY_FROM - value) / (BODY_FROM - KEEP_DARK_BELOW), 0.0, 1.0)
    for lamp in (TAIL_RGB, HEAD_RGB):
        keep[np.all(texture[..., :3] == np.asarray(lamp, np.uint8), axis=-1)] = 1.0
    return keep


def _luminance(rgb: np.ndarray) -> np.ndarray:
    return rgb @ np.array([0.299, 0.587, 0.114], np.float32)


def _hsv_jitter(rgb: np.ndarray, amount: float, rng: np.random.Generator) -> np.ndarray:
    img = Image.fromarray(np.clip(np.rint(rgb), 0, 255).astype(np.uint8))
    hsv = np.asarray(img.convert("HSV"), dtype=np.float32).copy()
    hsv[..., 0] = np.mod(hsv[..., 0] + 255.0 * rng.uniform(-amount, amount), 255.0)
    hsv[..., 1] = np.clip(hsv[..., 1] * rng.uniform(1 - amount, 1 + amount), 0, 255)
    hsv[..., 2] = np.clip(hsv[..., 2] * rng.uniform(1 - amount / 2, 1 + amount / 2), 0, 255)
    return np.asarray(Image.fromarray(np.rint(hsv).astype(np.uint8), "HSV").convert("RGB"), dtype=np.float32)


def _shading(rgb: np.ndarray, body: np.ndarray) -> np.ndarray:
    """The texture's brightness relative to the body's mean, ``(H, W, 1)`` (the livery's detail as
    shading under a new paint), limited to 0.6-1.4."""
    lum = _luminance(rgb)
    mean = float((lum * body).sum() / max(body.sum(), 1e-6))
    return np.clip(lum / max(mean, 1.0), 0.6, 1.4)[..., None]


def _paint(rng: np.random.Generator) -> np.ndarray:
    colours = np.array([c for c, _ in PAINTS], np.float32)
    p = np.array([w for _, w in PAINTS])
    c = colours[int(rng.choice(len(PAINTS), p=p / p.sum()))]
    return np.clip(c * rng.uniform(0.9, 1.1, 3), 0, 255)


def _pattern(shape: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """A random two-colour pattern ``(H, W, 3)``: a thresholded, upsampled low-resolution noise."""
    h, w = shape
    cells = int(rng.integers(2, 9))
    noise = rng.random((cells, cells)).astype(np.float32)
    field = np.asarray(Image.fromarray(noise, "F").resize((w, h), Image.Resampling.BICUBIC), np.float32)
    mix = np.clip((field - 0.5) * rng.uniform(3, 20) + 0.5, 0, 1)[..., None]
    a, b = _paint(rng), rng.uniform(0, 255, 3).astype(np.float32)
    return a * mix + b * (1 - mix)


_PREPARED: dict[int, tuple[Image.Image, tuple[np.ndarray, ...]]] = {}


def _prepared(texture: Image.Image) -> tuple[np.ndarray, ...]:
    """``(RGBA uint8, RGB float32, keep (H, W, 1), shading (H, W, 1))`` of an atlas, computed once
    per atlas object (the last 64 kept; the atlas is held so that its ``id`` stays unique)."""
    hit = _PREPARED.get(id(texture))
    if hit is None or hit[0] is not texture:
        tex = np.asarray(texture.convert("RGBA"))
        rgb = tex[..., :3].astype(np.float32)
        keep = keep_mask(tex)[..., None]
        if len(_PREPARED) >= 64:
            _PREPARED.clear()
        hit = _PREPARED[id(texture)] = (texture, (tex, rgb, keep, _shading(rgb, 1 - keep[..., 0])))
    return hit[1]


def body_texture(
    texture: Image.Image, rng: np.random.Generator, paint: float, jitter: float, pattern: float
) -> Image.Image:
    """A recoloured copy of an RGBA atlas (see the module docstring); the same size and alpha.

    One draw per call: with probability ``pattern`` a procedural pattern, else with probability
    ``paint`` a paint colour (:data:`PAINTS`), else the livery's hue/saturation/value jittered by
    ``jitter`` (returned unchanged when ``jitter`` is 0). Lamps and dark texels keep their colour.
    """
    tex, rgb, keep, shade = _prepared(texture)
    u = rng.random()
    if u < pattern:
        new = _pattern(tex.shape[:2], rng) * shade
    elif u < pattern + paint:
        new = _paint(rng) * shade
    elif jitter > 0:
        new = _hsv_jitter(rgb, jitter, rng)
    else:
        return texture
    out = keep * rgb + (1 - keep) * new
    return Image.fromarray(np.concatenate([np.clip(np.rint(out), 0, 255).astype(np.uint8), tex[..., 3:]], -1), "RGBA")


def sample_specular(rng: np.random.Generator, specular_max: float) -> dict[str, float]:
    """Shader settings of a metallic-like highlight: ``specular`` ``U(0, max)``, ``shininess``
    ``U(8, 64)``."""
    return {"specular": float(rng.uniform(0, specular_max)), "shininess": float(rng.uniform(8, 64))}


# ------------------------------------------------------------------------------------ lighting, pose


def sample_wide_light(rng: np.random.Generator) -> dict[str, Any]:
    """A light from anywhere on the camera's side (camera frame; ``z`` toward the camera at least
    -0.2, ``y`` up down to -0.3), ambient ``U(0.1, 0.65)``, intensity ``U(0.55, 1.5)``."""
    while True:
        v = rng.normal(size=3)
        v /= np.linalg.norm(v)
        if v[2] >= -0.2 and v[1] >= -0.3:
            break
    return {
        "light_dir": v.tolist(),
        "ambient": float(rng.uniform(0.1, 0.65)),
        "intensity": float(rng.uniform(0.55, 1.5)),
    }


def sample_elevation(rng: np.random.Generator, dist: str) -> float:
    """An elevation in radians from a named distribution (``street``: :data:`STREET_SHARE` uniform
    in 0-20 degrees, the rest uniform in 20-40 degrees).

    Raises:
        ValueError: ``dist`` is not ``street`` (``normal`` is drawn by the caller).
    """
    if dist != "street":
        raise ValueError(f"elevation_dist: expected one of {ELEVATION_DISTS}, got {dist!r}")
    if rng.random() < STREET_SHARE:
        return math.radians(rng.uniform(0.0, 20.0))
    return math.radians(rng.uniform(20.0, 40.0))


def sample_stretch(rng: np.random.Generator, stretch_max: float) -> np.ndarray:
    """``(3,)`` per-axis factors (width x, length y, height z), each ``U(1 - s, 1 + s)``."""
    return rng.uniform(1 - stretch_max, 1 + stretch_max, 3)


def stretched_point_sets(
    shapes: Sequence[np.ndarray], stretch_max: float, rng: np.random.Generator, draws: int = 8
) -> list[np.ndarray]:
    """Each ``(N, 3)`` shape stretched by ``draws`` factors of :func:`sample_stretch`: the shapes
    the renders show, for the dataset's cuboid ranges (unchanged shapes when ``stretch_max`` is 0)."""
    if stretch_max <= 0:
        return list(shapes)
    return [np.asarray(s) * sample_stretch(rng, stretch_max) for s in shapes for _ in range(draws)]


# ------------------------------------------------------------------------------------ backgrounds


def read_kitti_boxes(path: Path) -> list[tuple[float, float, float, float]]:
    """Every 2D box ``(x0, y0, x1, y1)`` of a KITTI ``label_2`` file (all classes, ``DontCare`` too).

    Raises:
        AssetError: a line has fewer than 8 fields or a box that is not a number (names the file).
    """
    boxes = []
    for k, line in enumerate(path.read_text().splitlines()):
        f = line.split()
        if not f:
            continue
        try:
            boxes.append(tuple(float(x) for x in f[4:8]))
        except ValueError as exc:
            raise AssetError(f"{path}:{k + 1}: not a KITTI label line ({exc})") from exc
        if len(boxes[-1]) != 4:
            raise AssetError(f"{path}:{k + 1}: not a KITTI label line (fewer than 8 fields)")
    return boxes  # type: ignore[return-value]


def overlaps(window: Sequence[float], boxes: Sequence[Sequence[float]], margin: float = 0.0) -> bool:
    """Whether ``window`` ``(x0, y0, x1, y1)`` overlaps any box grown by ``margin`` pixels."""
    x0, y0, x1, y1 = window
    return any(x0 < b[2] + margin and b[0] - margin < x1 and y0 < b[3] + margin and b[1] - margin < y1 for b in boxes)


def free_windows(
    size: tuple[int, int],
    boxes: Sequence[Sequence[float]],
    aspect: float,
    rng: np.random.Generator,
    min_height: int = 32,
    tries: int = 400,
    keep: int = 40,
    margin: float = 4.0,
) -> list[tuple[float, float, float, float]]:
    """Up to ``keep`` random windows of width/height ``aspect`` inside an image of ``size = (H, W)``
    that overlap none of ``boxes`` (grown by ``margin``), at least ``min_height`` pixels high."""
    h, w = size
    max_h = min(h, w / aspect)
    out: list[tuple[float, float, float, float]] = []
    if max_h < min_height:
        return out
    for _ in range(tries):
        ch = rng.uniform(min_height, max_h)
        cw = ch * aspect
        x0, y0 = rng.uniform(0, w - cw), rng.uniform(0, h - ch)
        win = (x0, y0, x0 + cw, y0 + ch)
        if not overlaps(win, boxes, margin):
            out.append(win)
            if len(out) >= keep:
                break
    return out


@dataclass
class StreetPhoto:
    """One photo of a background folder: its pixels and the object-free crop windows."""

    name: str
    image: np.ndarray  # (H, W, 3) uint8
    windows: list[tuple[float, float, float, float]]


class StreetBackgrounds:
    """Background crops from a folder of street photos (``SynthConfig.background_dir``).

    The folder holds photos (``*.png``, ``*.jpg``), or a KITTI-style ``image_2/`` with ``label_2/``
    beside it, whose boxes the crops avoid. Photos are split into train and test by a hash of their
    names (:func:`~nvsm.data.backgrounds.split_backgrounds`).

    Raises:
        AssetError: the folder has no photos, or no object-free window of the crop's shape.
    """

    def __init__(self, folder: str | Path, size: tuple[int, int], seed: int = 0) -> None:
        from nvsm.data.backgrounds import split_backgrounds

        root = Path(folder)
        images = root / "image_2" if (root / "image_2").is_dir() else root
        labels = root / "label_2" if (root / "label_2").is_dir() else None
        files = sorted(p for p in images.glob("*") if p.suffix.lower() in (".png", ".jpg", ".jpeg"))
        if not files:
            raise AssetError(f"background_dir: no photos (*.png, *.jpg) in {images}")
        h, w = size
        photos: list[StreetPhoto] = []
        for k, p in enumerate(files):
            with Image.open(p) as im:
                arr = np.asarray(im.convert("RGB"))
            boxes = read_kitti_boxes(labels / f"{p.stem}.txt") if labels and (labels / f"{p.stem}.txt").exists() else []
            wins = free_windows(arr.shape[:2], boxes, w / h, np.random.default_rng([seed, k]))
            if wins:
                photos.append(StreetPhoto(p.name, arr, wins))
        if not photos:
            raise AssetError(f"background_dir: no crop of {w}x{h}'s shape free of labelled objects in {root}")
        self.size = size
        self.photos = photos
        train, test = split_backgrounds([Background(p.name, p.image) for p in photos])
        names = {"train": {b.name for b in train}, "test": {b.name for b in test}}
        self.splits = {s: [p for p in photos if p.name in n] for s, n in names.items()}

    def crop(self, split: str, rng: np.random.Generator) -> np.ndarray:
        """A random object-free crop of a ``split`` photo, resized to ``size``, randomly mirrored."""
        pool = self.splits[split]
        photo = pool[int(rng.integers(len(pool)))]
        win = photo.windows[int(rng.integers(len(photo.windows)))]
        h, w = self.size
        a = np.asarray(Image.fromarray(photo.image).resize((w, h), Image.Resampling.BILINEAR, box=win))
        if rng.random() < 0.5:
            a = a[:, ::-1]
        return np.ascontiguousarray(a)


# ------------------------------------------------------------------------------------ one image


@dataclass
class ImageDraw:
    """What the options change for one image: its pose and light, the renderer's extra arguments
    (``specular``, ``shininess``, ``stretch``, ``texture``) and what the record stores."""

    pose: np.ndarray
    light: dict[str, Any]
    render: dict[str, Any]
    extra: dict[str, Any]


def check_config(cfg: Any) -> None:
    """Validate the realism fields of a ``SynthConfig``.

    Raises:
        ValueError: a field out of range (the message names the field).
    """
    for name in ("body_paint", "body_pattern", "background_share"):
        if not 0.0 <= getattr(cfg, name) <= 1.0:
            raise ValueError(f"{name}: a share in 0-1, got {getattr(cfg, name)}")
    if cfg.body_paint + cfg.body_pattern > 1.0:
        raise ValueError(f"body_paint + body_pattern: at most 1, got {cfg.body_paint + cfg.body_pattern}")
    for name, hi in (("body_hsv_jitter", 1.0), ("specular_max", 2.0), ("stretch_max", 0.5)):
        if not 0.0 <= getattr(cfg, name) <= hi:
            raise ValueError(f"{name}: expected 0-{hi}, got {getattr(cfg, name)}")
    if cfg.lighting not in ("default", "wide"):
        raise ValueError(f"lighting: expected 'default' or 'wide', got {cfg.lighting!r}")
    if cfg.elevation_dist not in ELEVATION_DISTS:
        raise ValueError(f"elevation_dist: expected one of {ELEVATION_DISTS}, got {cfg.elevation_dist!r}")
    if cfg.background_dir is not None and not Path(cfg.background_dir).is_dir():
        raise ValueError(f"background_dir: not a folder: {cfg.background_dir}")


def body_randomised(cfg: Any) -> bool:
    """Whether any body-paint option is on."""
    return cfg.body_paint > 0 or cfg.body_hsv_jitter > 0 or cfg.body_pattern > 0


def draw_image(cfg: Any, texture: Image.Image, pose: np.ndarray, light: dict[str, Any], rng_for: Any) -> ImageDraw:
    """Apply the options of ``cfg`` to one image drawn with the default ``pose`` and ``light``.

    ``rng_for(name)`` gives the image's own generator for each option (``"elevation"``,
    ``"light"``, ``"body"``, ``"specular"``, ``"stretch"``), so that the options do not change
    each other's draws. With every option off, ``pose`` and ``light`` come back unchanged and
    ``render`` and ``extra`` are empty.
    """
    render: dict[str, Any] = {}
    extra: dict[str, Any] = {}
    if cfg.elevation_dist != "normal":
        pose = pose.copy()
        pose[1] = sample_elevation(rng_for("elevation"), cfg.elevation_dist)
    if cfg.lighting == "wide":
        light = sample_wide_light(rng_for("light"))
    if body_randomised(cfg):
        render["texture"] = body_texture(
            texture, rng_for("body"), cfg.body_paint, cfg.body_hsv_jitter, cfg.body_pattern
        )
    if cfg.specular_max > 0:
        render.update(sample_specular(rng_for("specular"), cfg.specular_max))
        extra["specular"] = render["specular"]
    if cfg.stretch_max > 0:
        render["stretch"] = sample_stretch(rng_for("stretch"), cfg.stretch_max).tolist()
        extra["stretch"] = render["stretch"]
    return ImageDraw(pose, light, render, extra)
