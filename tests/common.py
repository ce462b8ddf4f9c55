"""What the tests share: the tiny rendered dataset's settings and the tiny training settings, written
once. ``conftest.py`` builds the datasets (session fixtures ``tiny_data`` and ``tiny_data_car_boat``);
the training settings come in every form a test needs, all from :data:`TINY_TRAIN`: a
:class:`~nvsm.train.TrainConfig` (:func:`tiny_train_config`), the keyword arguments of a demo or bench
profile (:func:`tiny_train_kwargs`), the sections of a run file (:func:`run_sections`) and ``nvsm
train`` flags (:func:`train_flags`). Also a random model's run folder (:func:`make_run`), renders of
its cuboid (:func:`render_photo`, :func:`write_tiny_dataset`) and a large PNG of a few kB
(:func:`png_header_only`), for the tests of ``nvsm.api``, ``nvsm predict``, the app and the detector.

Import it as ``from common import ...`` (pytest puts ``tests/`` on ``sys.path``, as for
``conftest.py``).
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any

TINY_DATA: dict[str, Any] = dict(categories=("car",), n_train=12, n_test=3, scale=0.25, seed=1, procedural=True)
"""The tiny rendered dataset (``nvsm.data.synth``, procedural cars at a quarter scale): 12 training
images (occlusion level 0) and 3 test images at each of the 4 occlusion levels (12), built in seconds."""

TINY_CAR_BOAT: dict[str, Any] = dict(categories=("car", "boat"), n_train=10, seed=3)
"""What the two-category tiny dataset changes in :data:`TINY_DATA`: cars and boats, 10 training
images each (the bench pools two categories; the builder writes several)."""

TINY_TRAIN: dict[str, Any] = dict(
    batch_size=4, pretrained=False, dim=16, n_vertices=300, clutter_size=64, bg_per_image=4
)
"""A tiny model and loss (random weights, 16 feature channels, 300 vertices): a training step in a
fraction of a second on the CPU. What the training settings of a test add to the defaults."""


def tiny_synth_config(**overrides: Any):
    """:data:`TINY_DATA` with ``overrides``, as a :class:`~nvsm.data.synth.SynthConfig`."""
    from nvsm.data.synth import SynthConfig

    return SynthConfig(**{**TINY_DATA, **overrides})


def tiny_train_kwargs(**overrides: Any) -> dict[str, Any]:
    """:data:`TINY_TRAIN` with ``overrides`` (what the profiles' ``train_kwargs`` take)."""
    return {**TINY_TRAIN, **overrides}


def tiny_train_config(data: str | Path, **overrides: Any):
    """The tiny :class:`~nvsm.train.TrainConfig`: the cars of ``data`` (as ``str(data)``) with
    :data:`TINY_TRAIN`; ``overrides`` win."""
    from nvsm.train import TrainConfig

    return TrainConfig(**{"data": str(data), "category": "car", **tiny_train_kwargs(**overrides)})


def run_sections(**overrides: Any) -> dict[str, dict[str, Any]]:
    """:data:`TINY_TRAIN` with ``overrides`` nested by section, as a run file holds them
    (``{"model": {...}, "loss": {...}, "optimisation": {...}}``; see :mod:`nvsm.config`)."""
    from nvsm.train import TrainConfig

    section = {f.name: f.metadata.get("section") for f in dataclasses.fields(TrainConfig)}
    out: dict[str, dict[str, Any]] = {}
    for name, value in tiny_train_kwargs(**overrides).items():
        out.setdefault(section[name], {})[name] = value
    return out


def train_flags(**overrides: Any) -> list[str]:
    """:data:`TINY_TRAIN` with ``overrides`` as ``nvsm train`` flags (``--batch-size 4 --no-pretrained
    ...``; true and false settings as ``--NAME`` and ``--no-NAME``)."""
    flags = []
    for name, value in tiny_train_kwargs(**overrides).items():
        flag = name.replace("_", "-")
        if isinstance(value, bool):
            flags.append(f"--{flag}" if value else f"--no-{flag}")
        else:
            flags += [f"--{flag}", str(value)]
    return flags


def shared_data(*parts: str) -> Path | None:
    """``$NVSM_SHARED/parts...`` (the shared data folder: real frames and photographs, never in the
    repository; ``conftest.py`` sets the variable to ``../shared`` beside the repository when that
    exists) when it exists, else ``None`` (the tests that need it skip)."""
    root = os.environ.get("NVSM_SHARED")
    if not root:
        return None
    path = Path(root).joinpath(*parts)
    return path if path.exists() else None


# A random model's run folder and renders of its cuboid (tests of nvsm.api, nvsm predict, the app,
# the detector, the speed report and the docs): no training, so what is checked does not depend on
# the weights.

CROP = (64, 168)
"""The crop size ``(H, W)`` of :func:`make_run`'s model: car crops at scale 0.25."""
FOCAL = 750.0
"""The focal length (pixels) of :func:`make_run`'s model and of :func:`render_photo`'s renders."""


def make_run(folder: Path, method: str = "nemo") -> Path:
    """A run folder ``folder`` holding ``model.pt``: a randomly initialised car model (seed 0, 16
    feature channels, 300 vertices, :data:`CROP`, :data:`FOCAL`) saved as ``method``; returns ``folder``."""
    import torch

    from nvsm.mesh import CATEGORY_DIMENSIONS
    from nvsm.model import ModelConfig, PoseModel

    torch.manual_seed(0)
    cfg = ModelConfig("car", CATEGORY_DIMENSIONS["car"], CROP, FOCAL, dim=16, n_vertices=300, clutter_size=64)
    model = PoseModel(cfg, pretrained=False)
    folder.mkdir(parents=True, exist_ok=True)
    model.save(folder / "model.pt", method)
    return folder


def render_photo(run, size: tuple[int, int], focal: float, azimuth_deg: float = 60.0):
    """A render of the cuboid of ``run`` (a :class:`~nvsm.api.LoadedRun`; its vertex features as
    colours) on black at ``azimuth_deg``, elevation 10 degrees, theta 0.1, distance 5: ``(H, W, 3)`` uint8."""
    import math

    from nvsm.geometry import Camera, make_poses
    from nvsm.render import render_features
    from nvsm.viz import pca_rgb

    m = run.model
    pose = make_poses(math.radians(azimuth_deg), math.radians(10), 0.1, 5.0)
    out = render_features(m.vertices, m.faces, m.memory.features, pose, Camera(focal, size), backend="torch")
    return pca_rgb(out.features, out.mask)[0]


def write_tiny_dataset(run, out: Path) -> Path:
    """Three rendered crops (:func:`render_photo`) of the cuboid of ``run`` with their poses, in the
    dataset format at ``out`` (car, test split, occlusion levels 0, 1, 0); returns ``out``."""
    import math

    from PIL import Image

    from nvsm.data.format import Annotation, DatasetWriter
    from nvsm.mesh import CATEGORY_DIMENSIONS

    with DatasetWriter(out, source="synthetic", generator={"cuboid_ranges": {"car": CATEGORY_DIMENSIONS["car"]}}) as w:
        for k, az in enumerate((30.0, 150.0, 260.0)):
            img = render_photo(run, CROP, FOCAL, az)
            rec = Annotation(
                id=f"r{k}",
                image="",
                category="car",
                azimuth=math.radians(az),
                elevation=math.radians(10),
                theta=0.1,
                distance=5.0,
                focal=FOCAL,
                principal=[CROP[1] / 2, CROP[0] / 2],
                bbox=[0.0, 0.0, float(CROP[1]), float(CROP[0])],
                height=CROP[0],
                width=CROP[1],
                instance=f"i{k}",
                source="synthetic",
                occlusion_level=k % 2,
            )
            w.add(rec, Image.fromarray(img), split="test")
    return out


def png_header_only(path: Path, width: int, height: int) -> Path:
    """A valid 1-bit greyscale PNG of ``width x height`` (all black) written row by row (a few kB)."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    comp = zlib.compressobj(9)
    row = b"\x00" + bytes((width + 7) // 8)
    idat = b"".join(comp.compress(row) for _ in range(height)) + comp.flush()
    ihdr = struct.pack(">IIBBBBB", width, height, 1, 0, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b""))
    return path
