"""The pose model of NeMo and NVSM: a feature extractor plus a neural cuboid with vertex features.

:class:`PoseModel` bundles the backbone (:mod:`nvsm.backbones`), the category's cuboid
(:mod:`nvsm.mesh`), the vertex bank and the clutter bank (:mod:`nvsm.memory`) and the crop camera;
it saves to and loads from one checkpoint file that also records the nvsm version, the method and
the category, so that a run folder from another version, method or category is refused with a clear
message.
"""

from __future__ import annotations

import logging
from dataclasses import MISSING, asdict, dataclass, fields
from pathlib import Path
from typing import Any

import torch

from nvsm.backbones import build_backbone
from nvsm.geometry import Camera
from nvsm.io import CheckpointError, load_checkpoint, save_checkpoint
from nvsm.memory import ClutterBank, VertexMemory
from nvsm.mesh import MESH_KINDS, CuboidMesh, build_mesh
from nvsm.pose import PoseConfig, PoseEstimator
from nvsm.validate import check_model_config, made_by
from nvsm.version import __version__

log = logging.getLogger(__name__)

CHECKPOINT_FORMAT = 1


@dataclass
class ModelConfig:
    """What defines a pose model (saved in every checkpoint).

    Attributes:
        category: the object category.
        cuboid_ranges: ``((x0, x1), (y0, y1), (z0, z1))`` of the neural cuboid.
        crop_size: ``(H, W)`` of the normalised crops.
        focal: focal length of the crops in pixels (3000 x crop scale).
        backbone: a name of :func:`nvsm.backbones.list_backbones`.
        dim: feature dimension ``D``.
        n_vertices: target vertex count of the cuboid.
        momentum: vertex-bank momentum.
        clutter_size: clutter-bank capacity.
        feature_source: ``"trained"`` (the backbone's decoder and head: NeMo's and NVSM's trained
            features, ``dim`` channels) or ``"imagenet"`` (the trunk's own ImageNet maps at
            ``imagenet_strides``, :meth:`nvsm.backbones.FeatureExtractor.pretrained_features`, whose
            channel count replaces ``dim``; the ``anchors`` method: no training of the features).
        imagenet_strides: the trunk strides of ``feature_source="imagenet"``.
        mesh: the neural mesh, one of :data:`nvsm.mesh.MESH_KINDS` (``"cuboid"``: the paper's).
        mesh_radial: the car-shaped mesh's ``(V,)`` radial scales (:func:`nvsm.mesh.radial_mean_surface`),
            stored here so that a saved model rebuilds its mesh without the car models; ``None`` for
            the cuboid.
    """

    category: str
    cuboid_ranges: tuple
    crop_size: tuple[int, int]
    focal: float
    backbone: str = "effnet-lite0"
    dim: int = 128
    n_vertices: int = 1000
    momentum: float = 0.9
    clutter_size: int = 2560
    feature_source: str = "trained"
    imagenet_strides: tuple[int, ...] = (8, 16)
    mesh: str = "cuboid"
    mesh_radial: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        if self.feature_source not in ("trained", "imagenet"):
            raise ValueError(f"feature_source: 'trained' or 'imagenet', got {self.feature_source!r}")
        if self.mesh not in MESH_KINDS:
            raise ValueError(f"mesh: one of {MESH_KINDS}, got {self.mesh!r}")
        if (self.mesh == "car") != (self.mesh_radial is not None):
            raise ValueError(f"mesh_radial: needed with mesh='car' and only then (mesh={self.mesh!r})")
        self.imagenet_strides = tuple(int(x) for x in self.imagenet_strides)
        if self.mesh_radial is not None:
            self.mesh_radial = tuple(float(x) for x in self.mesh_radial)

    @property
    def feature_dim(self) -> int:
        """Channels of the model's features: ``dim``, or the trunk's channels at ``imagenet_strides``."""
        if self.feature_source == "trained":
            return self.dim
        from nvsm.backbones import trunk_channels

        return sum(trunk_channels(self.backbone)[s] for s in self.imagenet_strides)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["cuboid_ranges"] = [list(r) for r in self.cuboid_ranges]
        d["crop_size"] = list(self.crop_size)
        if self.mesh_radial is not None:
            d["mesh_radial"] = list(self.mesh_radial)
        return d

    @staticmethod
    def from_dict(d: dict[str, Any]) -> ModelConfig:
        d = dict(d)
        d["cuboid_ranges"] = tuple(tuple(r) for r in d["cuboid_ranges"])
        d["crop_size"] = tuple(d["crop_size"])
        if "imagenet_strides" in d:
            d["imagenet_strides"] = tuple(d["imagenet_strides"])
        return ModelConfig(**d)


class PoseModel(torch.nn.Module):
    """Backbone + neural mesh (cuboid or car-shaped, :attr:`ModelConfig.mesh`) + vertex and clutter banks.

    Args:
        config: the :class:`ModelConfig`.
        pretrained: load the backbone's ImageNet weights (``False`` only for tests).
    """

    def __init__(self, config: ModelConfig, pretrained: bool = True):
        super().__init__()

        self.config = config
        self.backbone = build_backbone(config.backbone, dim=config.dim, pretrained=pretrained)
        self.mesh: CuboidMesh = build_mesh(config.cuboid_ranges, config.n_vertices, config.mesh, config.mesh_radial)
        self.register_buffer("vertices", self.mesh.vertices.clone())
        self.register_buffer("faces", self.mesh.faces.clone())
        self.memory = VertexMemory(self.mesh.n_vertices, config.feature_dim, momentum=config.momentum)
        self.clutter = ClutterBank(config.clutter_size, config.feature_dim)

    @property
    def stride(self) -> int:
        return int(self.backbone.stride)

    def crop_camera(self, principal: torch.Tensor | None = None) -> Camera:
        """The crop's camera (principal point at the crop centre unless given, ``(2,)`` or ``(B, 2)``)."""
        return Camera(self.config.focal, self.config.crop_size, principal)

    def grid_camera(self) -> Camera:
        """The camera of the stride-8 feature grid of a centred crop."""
        return self.crop_camera().for_stride(self.stride)

    def features(self, images: torch.Tensor) -> torch.Tensor:
        """``(B, 3, H, W)`` RGB in [0, 1] -> ``(B, D, H/8, W/8)`` unit features (``D`` =
        ``config.feature_dim``; the trunk's ImageNet maps with ``feature_source="imagenet"``)."""
        if self.config.feature_source == "imagenet":
            return self.backbone.pretrained_features(images, self.config.imagenet_strides)
        return self.backbone(images)

    @property
    def device(self) -> torch.device:
        """The device of the model's buffers and parameters (where :meth:`estimator` computes)."""
        return self.vertices.device

    def estimator(self, config: PoseConfig | None = None, device: torch.device | str | None = None) -> PoseEstimator:
        """A render-and-compare estimator with the current vertex features and clutter model.

        Args:
            config: the schedule (``None``: :class:`~nvsm.pose.PoseConfig`'s defaults).
            device: where it computes (``None``: the model's :attr:`device`, CPU or CUDA); its mesh,
                vertex and clutter features are copied there.
        """
        dev = self.device if device is None else torch.device(device)
        clutter = self.clutter.mean() if int(self.clutter.filled) > 0 else None
        return PoseEstimator(
            self.vertices.to(dev),
            self.faces.to(dev),
            self.memory.features.to(dev),
            None if clutter is None else clutter.to(dev),
            self.grid_camera(),
            config,
            imagenet_features=self.config.feature_source == "imagenet",
        )

    # ---------------------------------------------------------------- persistence
    def checkpoint(self, method: str, extra: dict[str, Any] | None = None) -> dict[str, Any]:
        return {
            "format": CHECKPOINT_FORMAT,
            "nvsm_version": __version__,
            "method": method,
            "model_config": self.config.to_dict(),
            "state": self.state_dict(),
            **(extra or {}),
        }

    def save(self, path: str | Path, method: str, extra: dict[str, Any] | None = None) -> None:
        """Write the checkpoint atomically (:func:`nvsm.io.save_checkpoint`; raises
        :class:`nvsm.io.WriteError` naming the file when it cannot be written)."""
        save_checkpoint(self.checkpoint(method, extra), path, what="model")

    @staticmethod
    def load(
        path: str | Path, method: str | None = None, category: str | None = None, map_location: str = "cpu"
    ) -> tuple[PoseModel, dict[str, Any]]:
        """Load a checkpoint; check its format, method and category.

        The file is loaded without running any code from it (:func:`nvsm.io.load_checkpoint`).

        Raises:
            CheckpointError: (a ``ValueError``) the file is missing, damaged, holds objects other
                than tensors and plain data, or is from another nvsm checkpoint format.
            ValueError: the file is from another method or category.
        """
        path = Path(path)
        ck = load_checkpoint(path, what="model", map_location=map_location)
        if ck.get("format") != CHECKPOINT_FORMAT or "model_config" not in ck or "state" not in ck:
            raise CheckpointError(
                f"{path}: checkpoint format {ck.get('format')} is not {CHECKPOINT_FORMAT} "
                f"(not an nvsm model, or {made_by(ck.get('nvsm_version'))}); retrain"
            )
        if method is not None and ck.get("method") != method:
            raise ValueError(f"{path}: a {ck['method']!r} run, not {method!r}")
        version = ck.get("nvsm_version")
        known = {f.name: f for f in fields(ModelConfig)}
        required = [n for n, f in known.items() if f.default is MISSING and f.default_factory is MISSING]
        mc = check_model_config(ck["model_config"], str(path), known, required, version)
        try:
            cfg = ModelConfig.from_dict(mc)
        except ValueError as exc:
            raise CheckpointError(f"{path}: model_config: {exc}") from None
        if category is not None and cfg.category != category:
            raise ValueError(f"{path}: trained for category {cfg.category!r}, not {category!r}")
        blog = logging.getLogger("nvsm.backbones")
        level = blog.level
        blog.setLevel(logging.ERROR)  # the random init is overwritten by the checkpoint next
        try:
            model = PoseModel(cfg, pretrained=False)
        finally:
            blog.setLevel(level)
        try:
            model.load_state_dict(ck["state"])
        except (RuntimeError, TypeError, AttributeError) as exc:
            first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
            lines = " ".join(str(exc).split())[:300]
            newer = version != __version__ or set(ck["model_config"]) - set(known)
            raise CheckpointError(
                f"{path}: the model's weights do not fit its settings ({lines or first})"
                + (f"; {made_by(version)}" if newer else "; the file is damaged: copy it again or retrain")
            ) from None
        return model, ck
