"""The types of the 3D-model pipeline (:mod:`nvsm.data.assets`): an instance's description
(:class:`AssetSpec`), the finished mesh (:class:`TexturedMesh`), its parts while it is built
(:class:`Part`, :class:`Material`) and the error the pipeline raises (:class:`AssetError`)."""

from __future__ import annotations

import dataclasses
import logging
import re
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from PIL import Image

if TYPE_CHECKING:  # pragma: no cover - typing only
    import trimesh

logger = logging.getLogger(__name__)


#: Native (AC3D file) axes -> canonical axes of a model facing -x (FlightGear), as rows of a rotation:
#: canonical = R @ native.
FRONT_MINUS_X: tuple[tuple[float, float, float], ...] = ((0, 0, 1), (1, 0, 0), (0, 1, 0))


class AssetError(RuntimeError):
    """A model could not be found, converted or loaded; the message names the file."""


@dataclasses.dataclass(frozen=True)
class AssetSpec:
    """One model instance that :func:`load_instance` can turn into a :class:`TexturedMesh`.

    Attributes:
        category: one of :data:`CATEGORIES`.
        name: unique within the category, e.g. ``"torcs/p406"`` or ``"fgai/A320/Lufthansa"``.
        package: the Debian package the model comes from.
        path: the AC3D model file.
        licence: licence of the model, as Debian's copyright file states it.
        texture_dirs: folders searched, in order, for the textures the model names (before
            the model's own folder); a FlightGear livery folder goes first.
        native_to_canonical: 3x3 rotation (rows) from the model's native axes to the
            canonical frame, see the module docstring.
        drop_objects: regular expression; AC3D objects whose name matches are dropped.
        drop_textures: regular expression; geometry whose texture name matches is dropped.
        remove_water_sheets: also drop large flat horizontal sheets at the bottom of the
            model that reach beyond the rest of it (wakes and sea patches of ships).
        wheels_xml: TORCS car description whose wheels are added as cylinders.
        texture_root: last resort for a texture not in ``texture_dirs``: any file of that
            name below this folder (FlightGear models borrow each other's textures).
    """

    category: str
    name: str
    package: str
    path: Path
    licence: str
    texture_dirs: tuple[Path, ...] = ()
    native_to_canonical: tuple[tuple[float, float, float], ...] = FRONT_MINUS_X
    drop_objects: str | None = None
    drop_textures: str | None = None
    remove_water_sheets: bool = False
    wheels_xml: Path | None = None
    texture_root: Path | None = None

    @property
    def key(self) -> str:
        """A file-system safe identifier, used as the cache folder name."""
        return re.sub(r"[^A-Za-z0-9._-]+", "_", self.name)


@dataclasses.dataclass
class TexturedMesh:
    """A triangle mesh in the canonical frame with one RGBA texture atlas.

    Attributes:
        vertices: (N, 3) float32 positions, canonical frame (bbox centred, longest extent 1).
        faces: (M, 3) int64 vertex indices, counter-clockwise where the source was
            consistent (AC3D models often are not: render without back-face culling).
        uv: (N, 2) float32 texture coordinates, ``(0, 0)`` = bottom-left of ``texture``.
        texture: RGBA atlas (top row first). Alpha below 0.5 marks see-through texels.
        spec: the instance this mesh was built from.
        native_scale: longest bounding-box extent in native units (metres).
        native_center: bounding-box centre in native units, canonical axes.
        timings: seconds spent in each stage while building (empty when read from cache).
    """

    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    texture: Image.Image
    spec: AssetSpec
    native_scale: float
    native_center: np.ndarray
    timings: dict[str, float] = dataclasses.field(default_factory=dict)

    @property
    def face_normals(self) -> np.ndarray:
        """(M, 3) float32 unit face normals (zero for degenerate faces)."""
        tri = self.vertices[self.faces].astype(np.float64)
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        length = np.linalg.norm(n, axis=1, keepdims=True)
        return (n / np.maximum(length, 1e-12)).astype(np.float32)

    def vertex_colours(self) -> np.ndarray:
        """(N, 4) uint8 texture colour sampled at each vertex (nearest texel)."""
        tex = np.asarray(self.texture.convert("RGBA"))
        h, w = tex.shape[:2]
        col = np.clip((self.uv[:, 0] * w).astype(np.int64), 0, w - 1)
        row = np.clip(((1.0 - self.uv[:, 1]) * h).astype(np.int64), 0, h - 1)
        return tex[row, col]

    def to_trimesh(self) -> trimesh.Trimesh:
        """The mesh as a ``trimesh.Trimesh`` with texture visuals (vertices kept as is)."""
        import trimesh

        material = trimesh.visual.material.SimpleMaterial(image=self.texture)
        visual = trimesh.visual.TextureVisuals(uv=self.uv, image=self.texture, material=material)
        return trimesh.Trimesh(self.vertices, self.faces, visual=visual, process=False)


# --------------------------------------------------------------------------- requirements


@dataclasses.dataclass
class Material:
    """One (object, AC3D material, texture) triple of the rewritten model."""

    name: str
    object: str
    colour: tuple[float, float, float]
    transparency: float
    texture: str | None = None  # PNG file name in the cache folder
    texture_source: str | None = None  # the name the AC3D file used
    dropped: bool = False
    ac_material: int = 0  # index of the AC3D material it copies


@dataclasses.dataclass
class Part:
    """Geometry of one material, before baking."""

    vertices: np.ndarray  # (n, 3) float64
    faces: np.ndarray  # (m, 3) int64
    uv: np.ndarray | None  # (n, 2) or None
    image: Image.Image | None  # RGBA texture or None for a flat colour
    image_key: str | None  # identifies the texture for sharing atlas space
    colour: tuple[float, float, float]
    label: str


def open_rgba(path: Path) -> Image.Image | None:
    if not path.is_file():
        return None
    try:
        with Image.open(path) as image:
            return image.convert("RGBA")
    except OSError as error:
        logger.warning("%s: cannot read (%s)", path, error)
        return None
