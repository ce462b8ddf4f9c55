"""The rendered benchmark: ``nvsm data synth``.

Real 3D vehicle models made by others (Debian game data, :mod:`nvsm.data.assets`) are rendered
headless with moderngl on EGL, textured and lit (random light direction and intensity), composited
on random crops of natural photos (:mod:`nvsm.data.backgrounds`), with the object placed exactly as
NeMo's crop normalisation expects: distance 5 (jittered), focal ``3000 * scale``, principal point at
the crop centre (jittered), crop size per category scaled by ``scale``.

* **Poses** like PASCAL3D+'s: azimuth uniform on ``[0, 2 pi)``, elevation mostly in -10..40 degrees
  (a normal of mean 12 and s.d. 12 degrees, clipped to -15..60), small in-plane rotation (s.d. 5
  degrees, clipped to 15).
* **Splits by instance**: a seeded quarter of each category's instances (at least 3) only appear in
  ``test``; train and test backgrounds are disjoint photos too.
* **Occlusion levels** (OccludedPASCAL3D+): every test image exists at L0 (none) and, with the same
  object, pose and background, at L1 20-40%, L2 40-60%, L3 60-80% of the object's area covered by
  pasted occluders (cut-outs of other rendered vehicles and texture patches from held-out photos),
  the covered fraction measured from the rendered masks and stored per image.
* **Deterministic**: each image draws from its own ``numpy`` generator seeded by
  ``(seed, category, split, index)``; the manifest (``dataset.json``) records the settings, the asset
  packages and versions, the instances of each split, the cuboid ranges (99% coverage of the
  instances' vertices) and a content hash.

The textured renderer is :mod:`nvsm.data.mesh_renderer`, compositing and occluders are
:mod:`nvsm.data.compositing` (their names are importable from here too).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import subprocess
import time
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image
from tqdm import tqdm

from nvsm.configs.synth import DEFAULT_CAR_MODELS, SYNTH_CROPS, SynthConfig
from nvsm.data import assets as A
from nvsm.data import realism as R
from nvsm.data.backgrounds import APT_PACKAGES as BG_PACKAGES
from nvsm.data.backgrounds import Background, load_backgrounds, random_crop, split_backgrounds
from nvsm.data.car_models import (
    check_sources,
    debian_car_packages,
    list_car_models,
    model_card,
    parse_car_models,
    split_by_source,
)
from nvsm.data.compositing import OCCLUSION_RANGES, composite, jitter_body_colour, occlude
from nvsm.data.format import Annotation, DatasetWriter
from nvsm.data.lamps import add_lamps
from nvsm.data.mesh_renderer import MeshRenderer, gl_projection
from nvsm.data.procedural import procedural_instances
from nvsm.geometry import CANONICAL_DISTANCE, CANONICAL_FOCAL
from nvsm.mesh import cuboid_dimensions_from_points

__all__ = [
    "SYNTH_CROPS",
    "OCCLUSION_RANGES",
    "SynthConfig",
    "gl_projection",
    "MeshRenderer",
    "jitter_body_colour",
    "degrade",
    "composite",
    "sample_pose",
    "sample_light",
    "occlude",
    "debian_package_versions",
    "load_instances",
    "split_instances",
    "render_cutouts",
    "build_synth",
]

log = logging.getLogger(__name__)

# ------------------------------------------------------------------------------------ photometric degradation


def degrade(image: np.ndarray, cfg: SynthConfig, rng: np.random.Generator) -> np.ndarray:
    """Blur, sensor noise and JPEG re-encoding of an ``(H, W, 3)`` uint8 image as ``cfg`` asks
    (:class:`SynthConfig`'s ``blur_max``, ``noise_max``, ``jpeg_quality_min``; all off by default)."""
    import io

    from PIL import ImageFilter

    img = image
    if cfg.blur_max > 0:
        img = np.asarray(Image.fromarray(img).filter(ImageFilter.GaussianBlur(float(rng.uniform(0, cfg.blur_max)))))
    if cfg.noise_max > 0:
        noisy = img.astype(np.float32) + rng.normal(0.0, float(rng.uniform(0, cfg.noise_max)), img.shape)
        img = np.clip(np.rint(noisy), 0, 255).astype(np.uint8)
    if cfg.jpeg_quality_min is not None:
        buf = io.BytesIO()
        Image.fromarray(img).save(buf, format="JPEG", quality=int(rng.integers(cfg.jpeg_quality_min, 96)))
        img = np.asarray(Image.open(io.BytesIO(buf.getvalue())).convert("RGB"))
    return img


# ------------------------------------------------------------------------------------ sampling


def _rng(seed: int, *keys: Any) -> np.random.Generator:
    return np.random.default_rng([seed] + [zlib.crc32(str(k).encode()) for k in keys])


def sample_pose(cfg: SynthConfig, rng: np.random.Generator) -> np.ndarray:
    """``(azimuth, elevation, theta, distance)`` radians, PASCAL3D+-like (see the module docstring)."""
    az = rng.uniform(0, 2 * math.pi)
    lo, hi = cfg.elevation_range_deg
    el = math.radians(float(np.clip(rng.normal(cfg.elevation_mean_deg, cfg.elevation_std_deg), lo, hi)))
    th = math.radians(float(np.clip(rng.normal(0.0, cfg.theta_std_deg), -cfg.theta_max_deg, cfg.theta_max_deg)))
    d = CANONICAL_DISTANCE * rng.uniform(1 - cfg.distance_jitter, 1 + cfg.distance_jitter)
    return np.array([az, el, th, d])


def sample_light(rng: np.random.Generator) -> dict[str, Any]:
    """A random light toward the camera side (camera frame), random ambient and intensity."""
    v = rng.normal(size=3)
    v[2] = abs(v[2]) + 0.3
    v[1] = abs(v[1])  # mostly from above
    return {
        "light_dir": (v / np.linalg.norm(v)).tolist(),
        "ambient": float(rng.uniform(0.25, 0.5)),
        "intensity": float(rng.uniform(0.75, 1.25)),
    }


# ------------------------------------------------------------------------------------ the build


def debian_package_versions(packages: Sequence[str]) -> dict[str, str | None]:
    """Installed versions of Debian packages (``None`` where not installed or no dpkg)."""
    out: dict[str, str | None] = {}
    for p in packages:
        try:
            r = subprocess.run(["dpkg-query", "-W", "-f=${Version}", p], capture_output=True, text=True, timeout=20)
            out[p] = r.stdout.strip() or None if r.returncode == 0 else None
        except (OSError, subprocess.SubprocessError):
            out[p] = None
    return out


def load_instances(category: str, cfg: SynthConfig, cache_dir: Path | None = None) -> list[A.TexturedMesh]:
    """The category's meshes: Debian models (at most ``cfg.max_instances``) or procedural ones."""
    if cfg.procedural:
        return procedural_instances(category, seed=cfg.seed)
    if category == "car" and tuple(cfg.car_models) != DEFAULT_CAR_MODELS:
        specs = list_car_models(parse_car_models(cfg.car_models), cache_dir)
    else:
        missing = A.missing_requirements([category])
        if missing:
            raise A.AssetError(
                "the Debian 3D models are not installed: missing "
                + "; ".join(missing)
                + ".\nInstall them with `nvsm data install` (root: apt-get), or pass --procedural for the clearly"
                " labelled parametric fallback (never reported as the benchmark)."
            )
        specs = A.list_instances(category)
    if len(specs) > cfg.max_instances:
        rng = _rng(cfg.seed, "instances", category)
        keep = sorted(rng.choice(len(specs), cfg.max_instances, replace=False).tolist())
        specs = [specs[i] for i in keep]
    return A.load_category(category, cache_dir, specs=specs)


def split_instances(names: Sequence[str], cfg: SynthConfig, category: str) -> tuple[list[int], list[int]]:
    """Indices of train and test instances: a seeded choice per model source (at least 3 test, 3
    train; see :func:`nvsm.data.car_models.split_by_source`). With ``n_train == 0`` (renders of
    unseen car models) every instance is a test instance."""
    n = len(names)
    if cfg.n_train == 0:
        return [], list(range(n))
    if n < 6:
        raise ValueError(f"{category}: need at least 6 instances to split by instance, got {n}")
    train, test = split_by_source(
        names, cfg.test_instance_fraction, lambda *key: _rng(cfg.seed, "split", category, *key)
    )
    if len(test) < 3 or len(train) < 3:
        raise ValueError(f"{category}: {len(train)} train and {len(test)} test instances; need 3 of each")
    return train, test


def render_cutouts(
    renderer: MeshRenderer, meshes: Sequence[A.TexturedMesh], cfg: SynthConfig, rng: np.random.Generator, n: int = 24
) -> list[np.ndarray]:
    """Premultiplied RGBA renders of vehicles (tightly cropped), used as occluders."""
    out = []
    h, w = renderer.size
    for _ in range(n):
        m = meshes[int(rng.integers(len(meshes)))]
        pose = sample_pose(cfg, rng)
        rgba = renderer.render(m, pose, CANONICAL_FOCAL * cfg.scale, (w / 2, h / 2), **sample_light(rng))
        ys, xs = np.nonzero(rgba[..., 3] > 0)
        if len(ys):
            out.append(rgba[ys.min() : ys.max() + 1, xs.min() : xs.max() + 1])
    return out


def _check_build(out: Path, cfg: SynthConfig, cache_dir: Path | None, overwrite: bool) -> None:
    """Refuse a build before any work: an unknown category, missing car-model sources, bad realism
    options, or an output the writer would refuse."""
    for c in cfg.categories:
        if c not in SYNTH_CROPS:
            raise ValueError(f"category: the rendered benchmark has {sorted(SYNTH_CROPS)}, not {c!r}")
    check_sources(cfg.car_models, cfg.categories, cfg.n_train, cache_dir)
    R.check_config(cfg)
    DatasetWriter.check_target(out, overwrite)  # before the backgrounds and meshes are loaded


def _generator_card(cfg: SynthConfig, bg_train: Sequence[Background], bg_test: Sequence[Background]) -> dict[str, Any]:
    """The manifest's ``generator`` entry before rendering: settings, asset package versions,
    backgrounds and camera (instances, models and cuboid ranges are filled in per category)."""
    generator: dict[str, Any] = {
        "command": "nvsm data synth",
        "config": dataclasses.asdict(cfg),
        "asset_packages": {}
        if cfg.procedural
        else debian_package_versions(
            sorted(
                {p for c in cfg.categories for p in A.APT_PACKAGES[c]}
                | set(A.APT_PACKAGES["converter"])
                | set(BG_PACKAGES)
                | set(debian_car_packages(cfg.car_models) if "car" in cfg.categories else ())
            )
        ),
        "backgrounds": {"train": [b.name for b in bg_train], "test": [b.name for b in bg_test]},
        "instances": {},
        "models": {},
        "cuboid_ranges": {},
        "camera": {
            "focal": CANONICAL_FOCAL * cfg.scale,
            "distance": CANONICAL_DISTANCE,
            "crop": {c: list(cfg.crop(c)) for c in cfg.categories},
        },
    }
    if cfg.procedural:
        generator["warning"] = "PROCEDURAL FALLBACK: parametric vehicles, not the rendered benchmark"
    return generator


@dataclass
class _Scene:
    """What every image of one category is rendered with."""

    category: str
    meshes: list[A.TexturedMesh]
    names: list[str]
    source: str
    size: tuple[int, int]
    renderer: MeshRenderer
    cutouts: list[np.ndarray]
    street: R.StreetBackgrounds | None


def _render_category(
    writer: DatasetWriter,
    cat: str,
    meshes: dict[str, list[A.TexturedMesh]],
    shapes: dict[str, list[np.ndarray]],
    cfg: SynthConfig,
    generator: dict[str, Any],
    source: str,
    bg_train: Sequence[Background],
    bg_test: Sequence[Background],
    bar: tqdm,
) -> None:
    """Render and write one category's train and test images, recording its instances, models,
    cuboid ranges (and street backgrounds) in ``generator``."""
    ms = meshes[cat]
    names = [m.spec.name for m in ms]
    tr_idx, te_idx = split_instances(names, cfg, cat)
    generator["instances"][cat] = {"train": [names[i] for i in tr_idx], "test": [names[i] for i in te_idx]}
    generator["models"][cat] = model_card(ms)
    shown = R.stretched_point_sets(shapes[cat], cfg.stretch_max, _rng(cfg.seed, "stretch-ranges", cat))
    generator["cuboid_ranges"][cat] = [list(r) for r in cuboid_dimensions_from_points(shown)]
    size = cfg.crop(cat)
    street = R.StreetBackgrounds(cfg.background_dir, size, cfg.seed) if cfg.background_dir else None
    if street is not None:
        generator["street_backgrounds"] = {s: [p.name for p in ps] for s, ps in street.splits.items()}
    renderer = MeshRenderer(size, cfg.supersample)
    others = [m for c2 in cfg.categories for m in meshes[c2]]
    cutouts = render_cutouts(renderer, others, cfg, _rng(cfg.seed, "cutouts", cat))
    scene = _Scene(cat, ms, names, source, size, renderer, cutouts, street)
    for split, n, idxs, bgs in (
        ("train", cfg.n_train, tr_idx, bg_train),
        ("test", cfg.n_test, te_idx, bg_test),
    ):
        for i in range(n):
            _render_image(writer, scene, cfg, split, i, idxs, bgs, bg_test if split == "test" else bg_train)
            bar.update(1)
    renderer.ctx.release()


def _render_image(
    writer: DatasetWriter,
    scene: _Scene,
    cfg: SynthConfig,
    split: str,
    i: int,
    idxs: Sequence[int],
    bgs: Sequence[Background],
    textures: Sequence[Background],
) -> None:
    """Render image ``i`` of ``split`` (one instance, pose, light and background drawn from its own
    generator) and write it at each occlusion level of the split (occluder patches from ``textures``)."""
    cat, ms, size = scene.category, scene.meshes, scene.size
    h, w = size
    focal = CANONICAL_FOCAL * cfg.scale
    rng = _rng(cfg.seed, cat, split, i)
    inst = idxs[int(rng.integers(len(idxs)))]
    mesh = ms[inst]
    pose = sample_pose(cfg, rng)
    pr = (
        w / 2 + rng.uniform(-1, 1) * cfg.principal_jitter * w,
        h / 2 + rng.uniform(-1, 1) * cfg.principal_jitter * h,
    )
    light = sample_light(rng)
    draw = R.draw_image(cfg, mesh.texture, pose, light, partial(_rng, cfg.seed, cat, split, i))
    pose, light = draw.pose, draw.light
    rgba = scene.renderer.render(mesh, pose, focal, pr, **light, **draw.render)
    bg = random_crop(bgs[int(rng.integers(len(bgs)))], size, rng)
    brng = _rng(cfg.seed, cat, split, i, "background")
    if scene.street is not None and brng.random() < cfg.background_share:
        bg = scene.street.crop(split, brng)
    prng = _rng(cfg.seed, cat, split, i, "photometric")  # own stream: the defaults stay as they were
    img = composite(jitter_body_colour(rgba, cfg.body_colour_jitter, prng), bg)
    mask = rgba[..., 3] >= 128
    if mask.sum() < 16:
        raise RuntimeError(f"{cat}/{split}/{i}: the object is not visible (pose {pose.tolist()})")
    ys, xs = np.nonzero(mask)
    bbox = [float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1)]
    levels = cfg.occlusion_levels if split == "test" else (0,)
    for level in levels:
        if level == 0:
            im, frac = img, 0.0
        else:
            im, frac, _ = occlude(img, mask, level, rng, scene.cutouts, textures)
        if cfg.blur_max > 0 or cfg.noise_max > 0 or cfg.jpeg_quality_min is not None:
            im = degrade(im, cfg, _rng(cfg.seed, cat, split, i, level, "degrade"))
        rid = f"{i:05d}" if split == "train" else f"{i:05d}_L{level}"
        rec = Annotation(
            id=rid,
            image="",
            category=cat,
            azimuth=float(pose[0]),
            elevation=float(pose[1]),
            theta=float(pose[2]),
            distance=float(pose[3]),
            focal=focal,
            principal=[float(pr[0]), float(pr[1])],
            bbox=bbox,
            height=h,
            width=w,
            instance=scene.names[inst],
            source=scene.source,
            occlusion_level=int(level),
            occlusion=float(frac),
            extra={"light": light, "base_image": f"{i:05d}", **draw.extra},
        )
        writer.add(rec, Image.fromarray(im), split=split, mask=Image.fromarray((mask * 255).astype(np.uint8)))


def build_synth(
    out: str | Path,
    cfg: SynthConfig | None = None,
    cache_dir: Path | None = None,
    overwrite: bool = False,
    progress: bool = True,
) -> Path:
    """Build the rendered benchmark into ``out`` (atomically); return its path.

    Raises:
        AssetError: the Debian models are missing (the message says how to install them or to
            use the procedural fallback).
        FileExistsError: ``out`` exists and ``overwrite`` is false.
    """
    cfg = cfg or SynthConfig()
    t0 = time.perf_counter()
    out = Path(out)
    _check_build(out, cfg, cache_dir, overwrite)
    backgrounds = load_backgrounds()
    if not backgrounds:
        raise A.AssetError(f"no background photos found; install the Debian packages {BG_PACKAGES} or scikit-image")
    bg_train, bg_test = split_backgrounds(backgrounds)
    meshes = {c: load_instances(c, cfg, cache_dir) for c in cfg.categories}
    shapes = {c: [m.vertices for m in ms] for c, ms in meshes.items()}  # the cuboids: the models as they are
    if cfg.lamps and "car" in meshes:
        meshes["car"] = [add_lamps(m, seed=zlib.crc32(m.spec.name.encode())) for m in meshes["car"]]
    source = "procedural" if cfg.procedural else "synthetic"
    generator = _generator_card(cfg, bg_train, bg_test)
    total = sum(cfg.n_train + cfg.n_test for _ in cfg.categories)
    with DatasetWriter(
        out, source=source, generator=generator, overwrite=overwrite, image_format=cfg.image_format
    ) as writer:
        bar = tqdm(total=total, desc="nvsm data synth", unit="img", disable=not progress)
        for cat in cfg.categories:
            _render_category(writer, cat, meshes, shapes, cfg, generator, source, bg_train, bg_test, bar)
        bar.close()
        generator["build_seconds"] = round(time.perf_counter() - t0, 1)
    return out
