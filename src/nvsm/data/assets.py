"""Normalised, textured triangle meshes of vehicles from Debian game-data packages.

Three categories are provided, each from GPL/Free-Art licensed game data that Debian
packages (nothing is downloaded at run time and nothing here should be redistributed):

==========  ==========================  ==============================================
category    Debian package              models
==========  ==========================  ==============================================
car         ``torcs-data``              ``cars/<car>/<car>.acc`` (bodies; wheels added)
aeroplane   ``flightgear-data-ai``      ``AI/Aircraft/<type>/Models/*.ac`` + a livery
boat        ``flightgear-data-models``  ``Models/Maritime/{Civilian,Military}/*.ac``,
                                        ``Models/Geometry/sailboat1/sailboat.ac``
==========  ==========================  ==============================================

Every model goes through the same pipeline (:func:`load_instance`):

1. the AC3D file is rewritten into a cache folder so that every (object, material,
   texture) triple gets a material of its own, texture names are resolved (liveries,
   odd Windows paths, SGI ``.rgb`` files) and the textures are copied there as PNG;
2. Debian's ``assimp`` converts it to Wavefront OBJ (``assimp export model.ac model.obj``);
3. ``trimesh`` loads the OBJ, one geometry per material, rotated into the canonical axes;
4. unwanted sub-geometry is dropped (wake and sea sheets of ships, propeller-blur discs,
   parts floating far from the body, invisible helper geometry), and TORCS cars get four
   wheels from their ``<car>.xml``;
5. all textures and material colours are baked into a single RGBA atlas, so that the
   result is one mesh with one texture;
6. the mesh is centred and scaled (see below); the result is cached.

Canonical frame (PASCAL3D+ CAD frame)
-------------------------------------
* ``+z`` is up;
* the object's front (car bonnet, aeroplane nose, boat bow) points toward ``-y``, so a
  PASCAL3D+ camera at azimuth 0, which sits on the ``-y`` axis looking toward ``+y``,
  sees the front;
* ``x`` is the lateral axis, ``+x`` is the object's own left-hand side (the frame is
  right-handed and reached from the native one by a rotation, never a mirroring); the
  objects are roughly mirror-symmetric about ``x = 0``;
* the origin is the centre of the axis-aligned bounding box and the longest bounding-box
  extent is 1.0 (:attr:`TexturedMesh.native_scale` keeps the size in native units, metres
  for all three packages).

Texture convention: :attr:`TexturedMesh.uv` follows OBJ/OpenGL, ``(0, 0)`` is the
bottom-left corner of :attr:`TexturedMesh.texture` (a PIL image stored top row first);
upload the image flipped vertically to sample it with these coordinates in OpenGL.

Native axes, found by inspection and checked on rendered contact sheets: all three
packages keep AC3D's ``+y`` up. TORCS cars face ``+x`` (their ``<car>.xml`` puts the
front axle at positive x), FlightGear aircraft and ships face ``-x`` (FlightGear's model
frame has ``x`` pointing aft). Exceptions are listed in ``_FRONT_OVERRIDES``.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import math
import os
import re
import shutil
import subprocess
import time
import xml.etree.ElementTree as ET
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from PIL import Image

from nvsm.io import json_text

if TYPE_CHECKING:  # pragma: no cover - typing only
    import trimesh

logger = logging.getLogger(__name__)

__all__ = [
    "APT_PACKAGES",
    "APT_RENDER_PACKAGES",
    "CATEGORIES",
    "PIP_PACKAGES",
    "PIP_RENDER_PACKAGES",
    "AssetError",
    "AssetSpec",
    "TexturedMesh",
    "default_cache_dir",
    "install_instructions",
    "list_instances",
    "load_category",
    "load_instance",
    "missing_requirements",
]

CATEGORIES: tuple[str, ...] = ("car", "aeroplane", "boat")

#: Debian packages: the converter, then the data package of each category.
APT_PACKAGES: dict[str, tuple[str, ...]] = {
    "converter": ("assimp-utils",),
    "car": ("torcs-data",),
    "aeroplane": ("flightgear-data-ai",),
    "boat": ("flightgear-data-models",),
}

#: Python packages: ``trimesh`` reads the OBJ files; ``moderngl`` is only needed to render.
PIP_PACKAGES: tuple[str, ...] = ("numpy", "pillow", "trimesh")
PIP_RENDER_PACKAGES: tuple[str, ...] = ("moderngl",)
#: Headless OpenGL through Mesa's EGL, for moderngl (already on a stock Debian machine).
APT_RENDER_PACKAGES: tuple[str, ...] = ("libegl1", "libegl-mesa0", "libgl1-mesa-dri")

#: Documented Debian install locations (override with the arguments of :func:`list_instances`
#: or the environment variables ``NVSM_TORCS_DIR`` / ``NVSM_FLIGHTGEAR_DIR``).
TORCS_DIR = Path(os.environ.get("NVSM_TORCS_DIR", "/usr/share/games/torcs"))
FLIGHTGEAR_DIR = Path(os.environ.get("NVSM_FLIGHTGEAR_DIR", "/usr/share/games/flightgear"))

#: Bump when the processing changes so that stale cached meshes are rebuilt.
CACHE_VERSION = 2

# native (AC3D file) axes -> canonical axes, as rows of a rotation: canonical = R @ native
_FRONT_PLUS_X: tuple[tuple[float, float, float], ...] = ((0, 0, -1), (-1, 0, 0), (0, 1, 0))
_FRONT_MINUS_X: tuple[tuple[float, float, float], ...] = ((0, 0, 1), (1, 0, 0), (0, 1, 0))


def _turned(rotation: tuple[tuple[float, float, float], ...], degrees: int
            ) -> tuple[tuple[float, float, float], ...]:
    """``Rz(degrees) @ rotation``: turn a canonical frame about the up axis."""
    c, s = round(math.cos(math.radians(degrees))), round(math.sin(math.radians(degrees)))
    turn = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=np.float64)
    rows = turn @ np.asarray(rotation, dtype=np.float64)
    return tuple((float(r[0]), float(r[1]), float(r[2])) for r in rows)


#: Models whose front does not follow their package's convention, by ``AssetSpec.name``
#: (found on the contact sheets: these ships are modelled along AC3D's z axis, bow at -z).
_FRONT_OVERRIDES: dict[str, tuple[tuple[float, float, float], ...]] = {
    name: _turned(_FRONT_MINUS_X, 90) for name in (
        "fgmodels/Civilian/LargeFerry",
        "fgmodels/Civilian/MerchantLivestockCarrier",
        "fgmodels/Military/Carrier_A01",
        "fgmodels/Military/LCM6",
        "fgmodels/Military/LHA1",
        "fgmodels/Military/PSC9",
    )
}

#: Ship models left out, as paths below ``Models/Maritime``: no bow to tell (a box barge),
#: or a near-copy of another instance.
_SHIPS_LEFT_OUT = {
    "Civilian/barge.ac": "a rectangular barge: front and back look the same",
    "Military/MaritimePrepositioningForceShip.ac":
        "same ship as Civilian/Maritime-Pre-Positioning-Ship",
    "Military/CG-57-high-detail/CG-57.ac": "180k-face version of Military/CG-57/CG57.ac",
}

_LICENCES = {
    "torcs-data": "GPL-2+ (TORCS data; see /usr/share/doc/torcs-data/copyright)",
    "torcs-data:free-art": "Free Art License (see /usr/share/doc/torcs-data/copyright)",
    "flightgear-data-ai": "GPL-2+ (see /usr/share/doc/flightgear-data-ai/copyright)",
    "flightgear-data-models": "GPL-2+ (see /usr/share/doc/flightgear-data-models/copyright)",
}

# Sub-geometry that is not part of the vehicle, matched on AC3D object and texture names.
_WATER_OBJECTS = r"(?i)(wake|ground|^sea|water|ocean|bow_?wave|spray|foam|splash)"
_AIRCRAFT_OBJECTS = (r"(?i)(prop.?(blur|disc|disk)|blur|prop\w*\.fast|shadow|flare|halo"
                     r"|^chute\b|parachute|drogue)")
_WATER_TEXTURES = r"(?i)(wake|foam|spray|steam)"
_AIRCRAFT_TEXTURES = r"(?i)(blur|propdisc|prop_spin|spinning|flare|halo)"

# FlightGear AI "aircraft" folders that hold no aeroplane (hot-air balloons, a science-fiction
# craft, a ferry boat, a hang-glider trike, the Space Shuttle), and helper models in a folder.
_NOT_AEROPLANES = {"balloon", "bluebird", "Ferry", "flash2a", "SpaceShuttle"}
_AIRCRAFT_HELPERS = r"(?i)(light|flare|exhaust|tank|wheels|banner|toggle|halo)"

_TEXTURE_SUFFIXES = (".png", ".rgb", ".rgba", ".sgi", ".bw", ".jpg", ".jpeg", ".bmp", ".tga")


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
    native_to_canonical: tuple[tuple[float, float, float], ...] = _FRONT_MINUS_X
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


def install_instructions(categories: Iterable[str] = CATEGORIES, render: bool = True) -> str:
    """Shell commands that install what :func:`load_instance` needs for ``categories``."""
    apt = list(APT_PACKAGES["converter"])
    for category in categories:
        _check_category(category)
        apt.extend(APT_PACKAGES[category])
    if render:
        apt.extend(APT_RENDER_PACKAGES)
    pip = list(PIP_PACKAGES) + (list(PIP_RENDER_PACKAGES) if render else [])
    return "\n".join([
        "apt-get update",
        "apt-get install -y --no-install-recommends " + " ".join(dict.fromkeys(apt)),
        "pip install " + " ".join(pip),
    ])


def missing_requirements(categories: Iterable[str] = CATEGORIES) -> list[str]:
    """What is missing to load ``categories`` here, as human-readable lines (empty if none)."""
    missing = []
    if shutil.which("assimp") is None:
        missing.append("the 'assimp' command (Debian package assimp-utils)")
    try:
        import trimesh  # noqa: F401
    except ImportError:
        missing.append("the Python package trimesh (pip install trimesh)")
    roots = {"car": TORCS_DIR / "cars", "aeroplane": FLIGHTGEAR_DIR / "AI" / "Aircraft",
             "boat": FLIGHTGEAR_DIR / "Models" / "Maritime"}
    for category in categories:
        _check_category(category)
        if not roots[category].is_dir():
            missing.append(f"{roots[category]} (Debian package {APT_PACKAGES[category][0]})")
    return missing


def default_cache_dir() -> Path:
    """``$NVSM_CACHE/assets``, else ``$XDG_CACHE_HOME/nvsm/assets`` (``~/.cache``)."""
    if "NVSM_CACHE" in os.environ:
        return Path(os.environ["NVSM_CACHE"]) / "assets"
    base = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache"))
    return base / "nvsm" / "assets"


def _check_category(category: str) -> None:
    if category not in CATEGORIES:
        raise ValueError(f"unknown category {category!r}; expected one of {CATEGORIES}")


# ---------------------------------------------------------------------------- instances


def list_instances(
    category: str,
    *,
    torcs_dir: Path | str = TORCS_DIR,
    flightgear_dir: Path | str = FLIGHTGEAR_DIR,
    all_liveries: bool = False,
    include_military_ships: bool = True,
) -> list[AssetSpec]:
    """The model instances of ``category`` that are installed here, sorted by name.

    Args:
        category: one of :data:`CATEGORIES`.
        torcs_dir: root of ``torcs-data``.
        flightgear_dir: root of ``flightgear-data-ai`` and ``flightgear-data-models``.
        all_liveries: aeroplanes only; one instance per (aircraft, livery) instead of one
            per aircraft type (same shape, different paint: 1000+ instances).
        include_military_ships: boats only; add the warships of ``Maritime/Military``.

    Returns:
        The specs; empty (with a logged warning) when the package is not installed.
    """
    _check_category(category)
    if category == "car":
        specs = _list_torcs(Path(torcs_dir))
    elif category == "aeroplane":
        specs = _list_fg_aircraft(Path(flightgear_dir), all_liveries)
    else:
        specs = _list_fg_ships(Path(flightgear_dir), include_military_ships)
    if not specs:
        logger.warning("no %s models found; install: %s", category,
                       install_instructions([category], render=False).replace("\n", "; "))
    return sorted(specs, key=lambda s: s.name)


def _list_torcs(root: Path) -> list[AssetSpec]:
    specs: list[AssetSpec] = []
    cars = root / "cars"
    if not cars.is_dir():
        return specs
    copyright_text = _read_text(Path("/usr/share/doc/torcs-data/copyright"))  # Debian's
    for car_dir in sorted(p for p in cars.iterdir() if p.is_dir()):
        model = car_dir / f"{car_dir.name}.acc"
        if not model.is_file():
            logger.debug("skipping %s: no %s", car_dir, model.name)
            continue
        licence = _dep5_licence(copyright_text, f"data/cars/models/{car_dir.name}/x")
        xml = car_dir / f"{car_dir.name}.xml"
        specs.append(AssetSpec(
            category="car", name=f"torcs/{car_dir.name}", package="torcs-data", path=model,
            licence=_LICENCES["torcs-data:free-art" if licence == "Free-Art-License"
                              else "torcs-data"],
            texture_dirs=(car_dir, root / "data" / "textures"),
            native_to_canonical=_FRONT_OVERRIDES.get(f"torcs/{car_dir.name}", _FRONT_PLUS_X),
            drop_objects=r"(?i)shadow",
            wheels_xml=xml if xml.is_file() else None,
        ))
    return specs


def _list_fg_aircraft(root: Path, all_liveries: bool) -> list[AssetSpec]:
    specs: list[AssetSpec] = []
    aircraft = root / "AI" / "Aircraft"
    if not aircraft.is_dir():
        return specs
    for type_dir in sorted(p for p in aircraft.iterdir() if p.is_dir()):
        if type_dir.name in _NOT_AEROPLANES:
            continue
        found = _fg_model_and_liveries(type_dir)
        if found is None:
            continue
        model, liveries = found
        chosen: Sequence[Path | None] = liveries if all_liveries and liveries else [
            _default_livery(liveries)]
        for livery in chosen:
            name = f"fgai/{type_dir.name}" + (f"/{livery.name}" if all_liveries and livery else "")
            dirs = tuple(d for d in (livery, type_dir / "Textures", model.parent / "Textures",
                                     model.parent / "Liveries", type_dir) if d is not None)
            specs.append(AssetSpec(
                category="aeroplane", name=name, package="flightgear-data-ai", path=model,
                licence=_LICENCES["flightgear-data-ai"], texture_dirs=dirs, texture_root=aircraft,
                native_to_canonical=_FRONT_OVERRIDES.get(name, _FRONT_MINUS_X),
                drop_objects=_AIRCRAFT_OBJECTS, drop_textures=_AIRCRAFT_TEXTURES,
            ))
    return specs


def _fg_model_and_liveries(type_dir: Path) -> tuple[Path, list[Path]] | None:
    """The main model of a FlightGear AI aircraft folder and the liveries used with it.

    The folder's ``*.xml`` files name a model (``<path>``, possibly through an
    ``include``d file) and a livery (``<texture-path>``); the model most of them use is
    taken. Without such files, the largest ``.ac`` that is not a helper (lights, flares,
    drop tanks) is taken, with every folder under ``Textures``.
    """
    uses: dict[Path, set[Path]] = {}
    for xml in sorted(type_dir.glob("*.xml")):
        model, livery = _fg_xml_paths(xml, depth=0)
        if model is not None and model.suffix.lower() == ".ac" and model.is_file():
            uses.setdefault(model, set())
            if livery is not None and livery.is_dir():
                uses[model].add(livery)
    if uses:
        model = max(uses, key=lambda p: (len(uses[p]) + 1, p.stat().st_size))
        liveries = sorted(uses[model]) or _liveries(type_dir)
        return model, liveries
    models = [p for p in [*type_dir.glob("*.ac"), *(type_dir / "Models").glob("*.ac")]
              if not re.search(_AIRCRAFT_HELPERS, p.stem)]
    if not models:
        return None
    return max(models, key=lambda p: (p.stat().st_size, p.name)), _liveries(type_dir)


def _fg_xml_paths(xml: Path, depth: int) -> tuple[Path | None, Path | None]:
    """``<path>`` and ``<texture-path>`` of a FlightGear model XML, following ``include``."""
    try:
        root = ET.parse(xml).getroot()
    except (ET.ParseError, OSError):
        return None, None
    model = root.findtext("path")
    livery = root.findtext("texture-path")
    model_path = xml.parent / model.strip() if model else None
    livery_path = xml.parent / livery.strip() if livery else None
    include = root.get("include")
    if include and depth < 4 and (model_path is None or livery_path is None):
        inc_model, inc_livery = _fg_xml_paths(xml.parent / include, depth + 1)
        model_path = model_path or inc_model
        livery_path = livery_path or inc_livery
    return model_path, livery_path


def _liveries(type_dir: Path) -> list[Path]:
    textures = type_dir / "Textures"
    if not textures.is_dir():
        return []
    return sorted(p for p in textures.iterdir() if p.is_dir())


def _default_livery(liveries: Sequence[Path]) -> Path | None:
    """The first airline livery by name; "Default" liveries are mostly blank paint kits."""
    painted = [p for p in liveries if not re.search(r"(?i)default|paint ?kit|blank", p.name)]
    candidates = painted or list(liveries)
    return candidates[0] if candidates else None


def _list_fg_ships(root: Path, include_military: bool) -> list[AssetSpec]:
    maritime = root / "Models" / "Maritime"
    models = sorted((maritime / "Civilian").glob("*.ac"))
    if include_military:
        models += sorted((maritime / "Military").glob("*.ac"))
        models += sorted((maritime / "Military").glob("*/*.ac"))
    sailboat = root / "Models" / "Geometry" / "sailboat1" / "sailboat.ac"
    if sailboat.is_file():
        models.append(sailboat)
    specs = []
    for model in models:
        relative = model.relative_to(maritime).as_posix() if model.is_relative_to(maritime) else ""
        if relative in _SHIPS_LEFT_OUT:
            logger.debug("leaving out %s: %s", model, _SHIPS_LEFT_OUT[relative])
            continue
        group = relative.split("/", 1)[0] if relative else model.parent.parent.name
        name = f"fgmodels/{group}/{model.stem}"
        specs.append(AssetSpec(
            category="boat", name=name, package="flightgear-data-models", path=model,
            licence=_LICENCES["flightgear-data-models"],
            texture_dirs=(model.parent, maritime / "Civilian", maritime / "Military"),
            texture_root=root / "Models",
            native_to_canonical=_FRONT_OVERRIDES.get(name, _FRONT_MINUS_X),
            drop_objects=_WATER_OBJECTS, drop_textures=_WATER_TEXTURES,
            remove_water_sheets=True,
        ))
    return specs


# ---------------------------------------------------------------------------- loading


def load_instance(
    spec: AssetSpec,
    cache_dir: Path | str | None = None,
    *,
    max_texture_size: int = 1024,
    max_atlas_size: int = 4096,
    refresh: bool = False,
) -> TexturedMesh:
    """Convert (or read back from the cache) one model as a canonical :class:`TexturedMesh`.

    Args:
        spec: from :func:`list_instances`.
        cache_dir: where converted OBJ files, textures and finished meshes are kept and
            reused (default :func:`default_cache_dir`); one sub-folder per instance.
        max_texture_size: longest side of one source texture (tiles included) in the atlas.
        max_atlas_size: longest side of the atlas; textures shrink to fit.
        refresh: ignore what the cache holds and convert again.

    Raises:
        AssetError: the model file is missing, assimp fails, or nothing drawable is left.
    """
    if not spec.path.is_file():
        raise AssetError(f"{spec.path}: model file not found (package {spec.package})")
    work = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    work = work / spec.category / spec.key
    work.mkdir(parents=True, exist_ok=True)
    settings = {"version": CACHE_VERSION, "source": _file_stamp(spec.path),
                "spec": _spec_json(spec), "max_texture_size": max_texture_size,
                "max_atlas_size": max_atlas_size}
    if not refresh:
        cached = _read_cached_mesh(work, spec, settings)
        if cached is not None:
            return cached

    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    table = _convert(spec, work, refresh=refresh, timings=timings)
    t1 = time.perf_counter()
    parts = _load_parts(work, table, spec)
    timings["load_obj"] = time.perf_counter() - t1
    t2 = time.perf_counter()
    rotation = np.asarray(spec.native_to_canonical, dtype=np.float64)
    for part in parts:
        part.vertices = part.vertices @ rotation.T
    if spec.remove_water_sheets:
        parts = _remove_water_sheets(parts, spec)
    parts = _remove_detached(parts, spec)
    if spec.wheels_xml is not None:
        parts += _torcs_wheels(spec, parts, rotation)
    parts = [p for p in parts if len(p.faces)]
    if not parts:
        raise AssetError(f"{spec.path}: no drawable triangles after conversion")
    vertices, faces, uv, atlas = _bake_atlas(parts, max_texture_size, max_atlas_size)
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    centre, extent = (lo + hi) / 2.0, float((hi - lo).max())
    if not extent > 0:
        raise AssetError(f"{spec.path}: degenerate geometry (zero extent)")
    mesh = TexturedMesh(
        vertices=((vertices - centre) / extent).astype(np.float32),
        faces=faces.astype(np.int64), uv=uv.astype(np.float32), texture=atlas, spec=spec,
        native_scale=extent, native_center=centre.astype(np.float32), timings=timings)
    timings["assemble"] = time.perf_counter() - t2
    _write_cached_mesh(work, mesh, settings)
    timings["total"] = time.perf_counter() - t0
    logger.debug("%s: %d faces, %s", spec.name, len(mesh.faces),
                 ", ".join(f"{k} {v:.2f}s" for k, v in timings.items()))
    return mesh


def load_category(
    category: str,
    cache_dir: Path | str | None = None,
    *,
    specs: Sequence[AssetSpec] | None = None,
    **kwargs: Any,
) -> list[TexturedMesh]:
    """Load every instance of ``category``, skipping (with a warning) those that fail.

    ``kwargs`` go to :func:`load_instance`; ``specs`` defaults to :func:`list_instances`.
    """
    meshes = []
    for spec in specs if specs is not None else list_instances(category):
        try:
            meshes.append(load_instance(spec, cache_dir, **kwargs))
        except AssetError as error:
            logger.warning("skipping %s: %s", spec.name, error)
    return meshes


# ----------------------------------------------------------------- AC3D -> OBJ conversion


@dataclasses.dataclass
class _Material:
    """One (object, AC3D material, texture) triple of the rewritten model."""

    name: str
    object: str
    colour: tuple[float, float, float]
    transparency: float
    texture: str | None = None          # PNG file name in the cache folder
    texture_source: str | None = None   # the name the AC3D file used
    dropped: bool = False
    ac_material: int = 0                # index of the AC3D material it copies


@dataclasses.dataclass
class _Part:
    """Geometry of one material, before baking."""

    vertices: np.ndarray                # (n, 3) float64
    faces: np.ndarray                   # (m, 3) int64
    uv: np.ndarray | None               # (n, 2) or None
    image: Image.Image | None           # RGBA texture or None for a flat colour
    image_key: str | None               # identifies the texture for sharing atlas space
    colour: tuple[float, float, float]
    label: str


_MATERIAL_RE = re.compile(r'^MATERIAL\s+"([^"]*)"(.*)$')
_QUOTED_RE = re.compile(r'^\s*(\w+)\s+"(.*)"')


def _convert(spec: AssetSpec, work: Path, *, refresh: bool,
             timings: dict[str, float]) -> list[_Material]:
    """Rewrite the AC3D file into ``work``, run assimp; reuse an up-to-date conversion."""
    table_file, obj = work / "materials.json", work / "model.obj"
    stamp = {"version": CACHE_VERSION, "source": _file_stamp(spec.path), "spec": _spec_json(spec)}
    if not refresh and table_file.is_file() and obj.is_file():
        try:
            saved = json.loads(table_file.read_text())
            if saved.get("stamp") == stamp:
                timings["convert"] = 0.0
                return [_Material(**m) for m in saved["materials"]]
        except (ValueError, TypeError, KeyError):
            logger.debug("%s: unreadable %s, converting again", spec.name, table_file)
    t0 = time.perf_counter()
    table = _rewrite_ac(spec, work)
    timings["rewrite_ac"] = time.perf_counter() - t0
    t1 = time.perf_counter()
    for stale in (obj, work / "model.mtl"):
        stale.unlink(missing_ok=True)
    try:
        result = subprocess.run(["assimp", "export", "model.ac", "model.obj"], cwd=work,
                                capture_output=True, text=True, timeout=300)
    except FileNotFoundError as error:
        raise AssetError(f"{spec.path}: the 'assimp' command is missing "
                         "(apt-get install assimp-utils)") from error
    except subprocess.TimeoutExpired as error:
        raise AssetError(f"{spec.path}: assimp took longer than 300 s") from error
    if result.returncode != 0 or not obj.is_file():
        tail = (result.stdout + result.stderr).strip().splitlines()[-3:]
        raise AssetError(f"{spec.path}: assimp export failed (exit {result.returncode}): "
                         + " | ".join(tail))
    timings["assimp"] = time.perf_counter() - t1
    table_file.write_text(json_text(
        {"stamp": stamp, "materials": [dataclasses.asdict(m) for m in table]}, indent=1))
    return table


def _rewrite_ac(spec: AssetSpec, work: Path) -> list[_Material]:
    """Copy the AC3D file to ``work/model.ac`` with one material per (object, mat, texture).

    AC3D attaches textures to objects, not materials, and assimp names every material it
    makes from the AC3D material name, so one AC3D material used under two textures would
    become two OBJ materials of one name. Giving each triple its own material keeps the
    link from OBJ geometry back to the object it came from (to drop wakes by name) and to
    its texture, which is resolved here and copied next to the OBJ as PNG.
    """
    try:
        lines = spec.path.read_text(encoding="latin-1").splitlines()
    except OSError as error:
        raise AssetError(f"{spec.path}: cannot read: {error}") from error
    if not lines or not lines[0].startswith("AC3D"):
        raise AssetError(f"{spec.path}: not an AC3D file (header {lines[:1]!r})")

    source_materials: list[tuple[str, tuple[float, float, float], float, str]] = []
    body: list[str] = []
    table: list[_Material] = []
    index: dict[tuple[int, int, str | None], int] = {}
    textures: dict[str, str | None] = {}
    drop_obj = re.compile(spec.drop_objects) if spec.drop_objects else None
    drop_tex = re.compile(spec.drop_textures) if spec.drop_textures else None
    object_id, object_name, texture_name, seen_texture = -1, "", None, False
    texrep, texoff = (1.0, 1.0), (0.0, 0.0)
    i = 1
    try:
        while i < len(lines):
            line = lines[i]
            token = line.split(maxsplit=1)[0] if line.strip() else ""
            if token == "MATERIAL":
                source_materials.append(_parse_material(line, spec.path))
            elif token == "MAT":
                raise AssetError(f"{spec.path}: AC3D 'MAT ... ENDMAT' materials are not supported")
            elif token == "OBJECT":
                object_id, object_name, texture_name, seen_texture = object_id + 1, "", None, False
                texrep, texoff = (1.0, 1.0), (0.0, 0.0)
                body.append(line)
            elif token == "name":
                match = _QUOTED_RE.match(line)
                object_name = match.group(2) if match else line.split(maxsplit=1)[-1]
                body.append(line)
            elif token == "data":  # free text of the given length, possibly over several lines
                body.append(line)
                remaining = int(line.split()[1])
                while remaining > 0 and i + 1 < len(lines):
                    i += 1
                    body.append(lines[i])
                    remaining -= len(lines[i]) + 1
            elif token == "texture":
                if not seen_texture:  # TORCS' .acc repeats it for extra texture units
                    seen_texture = True
                    match = _QUOTED_RE.match(line)
                    texture_name = match.group(2) if match else line.split()[1]
                    if texture_name not in textures:
                        textures[texture_name] = _copy_texture(texture_name, spec, work,
                                                               len(textures))
                    local = textures[texture_name]
                    if local is not None:
                        body.append(f'texture "{local}"')
            elif token in ("texrep", "texoff"):  # assimp keeps these out of the OBJ: bake them
                values = [float(v) for v in line.split()[1:3]]
                if token == "texrep":
                    texrep = (values[0], values[1])
                else:
                    texoff = (values[0], values[1])
            elif token == "numvert":
                count = int(line.split()[1])
                body.extend(lines[i:i + count + 1])
                i += count
            elif token == "refs":
                count = int(line.split()[1])
                body.append(line)
                for ref in lines[i + 1:i + count + 1]:
                    body.append(_transform_ref(ref, texrep, texoff))
                i += count
            elif token == "mat":
                mat = int(line.split()[1])
                key = (object_id, mat, texture_name)
                if key not in index:
                    if not 0 <= mat < len(source_materials):
                        raise AssetError(f"{spec.path}: object {object_name!r} uses material {mat}"
                                         f" of {len(source_materials)}")
                    _, colour, transparency, _ = source_materials[mat]
                    dropped = bool(
                        (drop_obj is not None and drop_obj.search(object_name))
                        or (drop_tex is not None and texture_name
                            and drop_tex.search(texture_name)))
                    index[key] = len(table)
                    table.append(_Material(
                        name=f"p{len(table):04d}", object=object_name, colour=colour,
                        transparency=transparency, texture=textures.get(texture_name or ""),
                        texture_source=texture_name, dropped=dropped, ac_material=mat))
                body.append(f"mat {index[key]}")
            else:
                body.append(line)
            i += 1
    except (ValueError, IndexError) as error:
        raise AssetError(f"{spec.path}: cannot parse line {i + 1}: {error}") from error

    header = [lines[0]]
    for material in table:
        rest = source_materials[material.ac_material][3]
        header.append(f'MATERIAL "{material.name}"{rest}')
    if not table:  # keep assimp happy on models without surfaces
        header.append('MATERIAL "p0000" rgb 1 1 1 amb 1 1 1 emis 0 0 0 spec 0 0 0 shi 0 trans 0')
    (work / "model.ac").write_text("\n".join(header + body) + "\n", encoding="latin-1")
    return table


def _transform_ref(line: str, texrep: tuple[float, float], texoff: tuple[float, float]) -> str:
    """``index u v ...`` with AC3D's ``uv * texrep + texoff`` applied to the first UV pair."""
    if texrep == (1.0, 1.0) and texoff == (0.0, 0.0):
        return line
    words = line.split()
    if len(words) < 3:
        return line
    u = float(words[1]) * texrep[0] + texoff[0]
    v = float(words[2]) * texrep[1] + texoff[1]
    return " ".join([words[0], f"{u:.6g}", f"{v:.6g}", *words[3:]])


def _parse_material(line: str, path: Path) -> tuple[str, tuple[float, float, float], float, str]:
    match = _MATERIAL_RE.match(line)
    if not match:
        raise AssetError(f"{path}: cannot parse {line!r}")
    rest = match.group(2)
    words = rest.split()
    colour = (1.0, 1.0, 1.0)
    transparency = 0.0
    try:
        if "rgb" in words:
            k = words.index("rgb")
            colour = tuple(float(v) for v in words[k + 1:k + 4])  # type: ignore[assignment]
        if "trans" in words:
            transparency = float(words[words.index("trans") + 1])
    except (ValueError, IndexError) as error:
        raise AssetError(f"{path}: cannot parse {line!r}") from error
    return match.group(1), colour, transparency, rest


def _copy_texture(name: str, spec: AssetSpec, work: Path, number: int) -> str | None:
    """Find the texture a model names, save it as PNG in ``work``; None if not found."""
    source = _find_texture(name, spec)
    if source is None:
        logger.warning("%s: texture %r not found; using the material colour", spec.path, name)
        return None
    local = f"tex{number:03d}_{re.sub(r'[^A-Za-z0-9_-]+', '_', source.stem)}.png"
    try:
        with Image.open(source) as image:
            image.convert("RGBA").save(work / local, compress_level=1)
    except (OSError, ValueError) as error:
        logger.warning("%s: cannot read texture %s (%s); using the material colour",
                       spec.path, source, error)
        return None
    return local


def _find_texture(name: str, spec: AssetSpec) -> Path | None:
    clean = name.replace("\\", "/")
    base = clean.rsplit("/", 1)[-1]
    model_dir = spec.path.parent
    candidates: list[Path] = []
    if not clean.startswith("/") and ":" not in clean:
        candidates.append(model_dir / clean)
    candidates += [d / base for d in spec.texture_dirs] + [model_dir / base]
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    # case-insensitive, and another image format of the same stem (.rgb shipped as .png)
    stem = Path(base).stem.lower()
    for folder in (*spec.texture_dirs, model_dir):
        if not folder.is_dir():
            continue
        best = None
        for entry in folder.iterdir():
            if entry.name.lower() == base.lower():
                return entry
            if entry.stem.lower() == stem and entry.suffix.lower() in _TEXTURE_SUFFIXES:
                best = best or entry
        if best is not None:
            return best
    if spec.texture_root is not None:
        found = _file_index(spec.texture_root).get(base.lower())
        if found:
            return found[0]
    return None


@functools.lru_cache(maxsize=8)
def _file_index(root: Path) -> dict[str, list[Path]]:
    """Image files below ``root`` by lower-case name."""
    index: dict[str, list[Path]] = {}
    for folder, _, files in os.walk(root):
        for name in files:
            if name.lower().endswith(_TEXTURE_SUFFIXES):
                index.setdefault(name.lower(), []).append(Path(folder) / name)
    for paths in index.values():
        paths.sort()
    return index


def _load_parts(work: Path, table: list[_Material], spec: AssetSpec) -> list[_Part]:
    """Read ``work/model.obj`` with trimesh, one :class:`_Part` per kept material."""
    import trimesh

    by_name = {m.name: m for m in table}
    try:
        scene = trimesh.load(work / "model.obj", force="scene", process=False)
    except Exception as error:  # trimesh raises many types on bad files
        raise AssetError(f"{spec.path}: trimesh cannot read the converted "
                         f"{work / 'model.obj'}: {error}") from error
    if not isinstance(scene, trimesh.Scene):
        raise AssetError(f"{spec.path}: trimesh read {work / 'model.obj'} as {type(scene)}")
    images: dict[str, Image.Image] = {}
    parts = []
    for geometry_name, geometry in scene.geometry.items():
        if not isinstance(geometry, trimesh.Trimesh) or len(geometry.faces) == 0:
            continue
        visual = geometry.visual
        material_name = getattr(getattr(visual, "material", None), "name", None) or geometry_name
        material = by_name.get(material_name) or by_name.get(geometry_name.split("_")[0])
        if material is None:
            logger.warning("%s: geometry %r has no known material; kept as grey",
                           spec.path, geometry_name)
            material = _Material(geometry_name, geometry_name, (0.6, 0.6, 0.6), 0.0)
        if material.dropped or material.transparency > 0.9:
            logger.debug("%s: dropped object %r (texture %r, transparency %.2f)", spec.name,
                         material.object, material.texture_source, material.transparency)
            continue
        uv = getattr(visual, "uv", None)
        image = None
        if material.texture is not None:
            if material.texture not in images:
                with Image.open(work / material.texture) as img:
                    images[material.texture] = img.convert("RGBA")
            image = images[material.texture]
            if uv is None or len(uv) != len(geometry.vertices):
                logger.info("%s: object %r has texture %r but no UVs; using its mean colour",
                            spec.path, material.object, material.texture_source)
                uv = None
        parts.append(_Part(
            vertices=np.asarray(geometry.vertices, dtype=np.float64),
            faces=np.asarray(geometry.faces, dtype=np.int64),
            uv=None if uv is None else np.asarray(uv, dtype=np.float64),
            image=image, image_key=material.texture, colour=material.colour,
            label=material.object))
    return parts


# ------------------------------------------------------------------ geometry clean-up


def _remove_water_sheets(parts: list[_Part], spec: AssetSpec) -> list[_Part]:
    """Drop large, flat, horizontal parts at the bottom that reach beyond everything else.

    Wakes and sea patches of ship models are such sheets. A flat hull bottom or a deck is
    not removed: it lies within the footprint of the rest of the model.
    """
    if len(parts) < 2:
        return parts
    boxes = [(p.vertices.min(axis=0), p.vertices.max(axis=0)) for p in parts]
    lo = np.min([b[0] for b in boxes], axis=0)
    hi = np.max([b[1] for b in boxes], axis=0)
    size = float((hi - lo).max())
    kept = []
    for part, (plo, phi) in zip(parts, boxes, strict=True):
        extent = phi - plo
        flat = extent[2] < 0.01 * size and extent[:2].max() > 0.1 * size
        low = plo[2] < lo[2] + 0.15 * (hi[2] - lo[2])
        if flat and low:
            others = [b for b, q in zip(boxes, parts, strict=True) if q is not part]
            olo = np.min([b[0] for b in others], axis=0)
            ohi = np.max([b[1] for b in others], axis=0)
            beyond = max(float((olo[:2] - plo[:2]).max()), float((phi[:2] - ohi[:2]).max()))
            if beyond > 0.02 * size:
                logger.info("%s: removed water sheet %r (%.0f x %.0f, reaches %.1f beyond)",
                            spec.path, part.label, extent[0], extent[1], beyond)
                continue
        kept.append(part)
    return kept


def _remove_detached(parts: list[_Part], spec: AssetSpec, gap: float = 0.05,
                     max_share: float = 0.05) -> list[_Part]:
    """Drop small groups of parts that float far away from the main body.

    Parts whose bounding boxes, grown by ``gap`` times the model size, touch are grouped;
    groups other than the one with most faces are dropped when they hold under
    ``max_share`` of the faces and stay ``gap`` away from it (a trawler's net floats, a
    deployed brake parachute).
    """
    if len(parts) < 2:
        return parts
    lo = np.array([p.vertices.min(axis=0) for p in parts])
    hi = np.array([p.vertices.max(axis=0) for p in parts])
    margin = gap * float((hi.max(axis=0) - lo.min(axis=0)).max())
    group = list(range(len(parts)))

    def find(i: int) -> int:
        while group[i] != i:
            group[i] = group[group[i]]
            i = group[i]
        return i

    touching = np.all((lo[:, None] - margin <= hi[None]) & (lo[None] <= hi[:, None] + margin),
                      axis=2)
    for i, j in zip(*np.nonzero(np.triu(touching, 1)), strict=True):
        group[find(int(i))] = find(int(j))
    roots = [find(i) for i in range(len(parts))]
    faces: dict[int, int] = {}
    for root, part in zip(roots, parts, strict=True):
        faces[root] = faces.get(root, 0) + len(part.faces)
    main = max(faces, key=faces.__getitem__)
    total = sum(faces.values())
    kept = []
    for root, part in zip(roots, parts, strict=True):
        if root != main and faces[root] < max_share * total:
            logger.info("%s: removed detached part %r (%d faces)", spec.path, part.label,
                        len(part.faces))
            continue
        kept.append(part)
    return kept


def _torcs_wheels(spec: AssetSpec, parts: list[_Part], rotation: np.ndarray) -> list[_Part]:
    """Four tyre cylinders from the TORCS ``<car>.xml`` (wheels are not in the body model).

    TORCS' car frame has x forward, y left, z up, metres; an AC3D body file stores
    (x, z, -y). Axle ``xpos``, wheel ``ypos``, rim diameter, tyre width and aspect ratio
    give each wheel; it stands on a ground plane ``ride height`` below the body's floor.
    The tread is dark, the sides show the first quarter of the car's ``tex-wheel.rgb``.
    """
    assert spec.wheels_xml is not None
    try:
        root = ET.parse(spec.wheels_xml).getroot()
    except (ET.ParseError, OSError) as error:
        logger.warning("%s: cannot read wheel positions (%s); no wheels", spec.wheels_xml, error)
        return []
    sections = {s.get("name"): s for s in root.iter("section")}

    def number(section: str, attribute: str, default: float | None = None) -> float:
        node = sections.get(section)
        for att in node.findall("attnum") if node is not None else []:
            if att.get("name") == attribute:
                value, unit = float(att.get("val", "nan")), (att.get("unit") or "").lower()
                return value * {"in": 0.0254, "mm": 0.001, "cm": 0.01, "ft": 0.3048}.get(unit, 1.0)
        if default is None:
            raise KeyError(f"{section}/{attribute}")
        return default

    # canonical <- torcs: canonical = rotation @ ac, ac = (x, z, -y)
    torcs_to_ac = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])
    to_canonical = rotation @ torcs_to_ac
    floor_z = min(float(p.vertices[:, 2].min()) for p in parts)
    wheel_image = _open_rgba(spec.path.parent / "tex-wheel.rgb")
    wheels = []
    for axle, sides in (("Front Axle", ("Front Right Wheel", "Front Left Wheel")),
                        ("Rear Axle", ("Rear Right Wheel", "Rear Left Wheel"))):
        for side in sides:
            try:
                x = number(axle, "xpos")
                y = number(side, "ypos")
                radius = number(side, "rim diameter") / 2 + number(side, "tire width") * number(
                    side, "tire height-width ratio")
                width = number(side, "tire width")
                ride = number(side, "ride height", 0.1)
            except (KeyError, ValueError) as error:
                logger.warning("%s: wheel %r incomplete (%s); skipped", spec.wheels_xml, side,
                               error)
                continue
            centre = to_canonical @ np.array([x, y, 0.0])
            centre[2] = floor_z - ride + radius
            axis = to_canonical @ np.array([0.0, 1.0, 0.0])
            wheels += _cylinder(centre, axis, radius, width, wheel_image, f"wheel {side}")
    return wheels


def _cylinder(centre: np.ndarray, axis: np.ndarray, radius: float, width: float,
              side_image: Image.Image | None, label: str, segments: int = 24) -> list[_Part]:
    """A closed cylinder as two parts: a dark tread and two textured (or grey) sides."""
    axis = axis / np.linalg.norm(axis)
    helper = np.array([0.0, 0.0, 1.0]) if abs(axis[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    e1 = np.cross(axis, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    angle = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    ring = np.cos(angle)[:, None] * e1 + np.sin(angle)[:, None] * e2
    half = axis * width / 2
    outer = centre + half + radius * ring
    inner = centre - half + radius * ring
    k = np.arange(segments)
    nxt = (k + 1) % segments
    tread_faces = np.concatenate([np.stack([k, nxt, segments + nxt], 1),
                                  np.stack([k, segments + nxt, segments + k], 1)])
    tread = _Part(np.concatenate([outer, inner]), tread_faces, None, None, None,
                  (0.06, 0.06, 0.06), label)
    # sides: a fan around the centre, uv in the top-left quarter of TORCS' wheel texture
    side_vertices: list[np.ndarray] = []
    side_faces: list[np.ndarray] = []
    side_uv: list[np.ndarray] = []
    for sign, rim in ((1, outer), (-1, inner)):
        base = len(side_vertices) * (segments + 1)
        side_vertices.append(np.concatenate([(centre + sign * half)[None], rim]))
        fan = np.stack([np.full(segments, base), base + 1 + k, base + 1 + nxt], 1)
        side_faces.append(fan if sign > 0 else fan[:, ::-1])
        side_uv.append(np.concatenate([[[0.25, 0.75]], np.stack(
            [0.25 + 0.245 * np.cos(angle), 0.75 + 0.245 * np.sin(angle)], 1)]))
    sides = _Part(np.concatenate(side_vertices), np.concatenate(side_faces),
                  np.concatenate(side_uv) if side_image is not None else None,
                  side_image, "tex-wheel" if side_image is not None else None,
                  (1.0, 1.0, 1.0) if side_image is not None else (0.45, 0.45, 0.45), label)
    return [tread, sides]


# ------------------------------------------------------------------------ texture atlas


@dataclasses.dataclass
class _Rect:
    """Atlas space for one texture (tiled over its UV range) or one flat colour."""

    pixels: np.ndarray                  # (h, w, 4) uint8, without padding
    u0: int = 0
    v0: int = 0
    tiles_u: int = 1
    tiles_v: int = 1
    flat: bool = False
    x: int = 0
    y: int = 0


_PAD = 2
_MAX_TILES = 64


def _bake_atlas(parts: list[_Part], max_texture_size: int, max_atlas_size: int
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
            rects[key] = _make_rect(key, [parts[i] for i in members],
                                    max(4, int(max_texture_size * scale)))
        width, height = _pack(list(rects.values()))
        if max(width, height) <= max_atlas_size:
            break
        scale *= 0.7 * max_atlas_size / max(width, height)
    else:  # pragma: no cover - only for absurd inputs
        raise AssetError(f"cannot fit {len(rects)} textures into a {max_atlas_size} atlas")

    atlas = np.zeros((height, width, 4), dtype=np.uint8)
    for rect in rects.values():
        padded = np.pad(rect.pixels, ((_PAD, _PAD), (_PAD, _PAD), (0, 0)), mode="edge")
        atlas[rect.y:rect.y + padded.shape[0], rect.x:rect.x + padded.shape[1]] = padded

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
    return (np.concatenate(vertices), np.concatenate(faces), np.concatenate(uvs),
            Image.fromarray(atlas, "RGBA"))


def _make_rect(key: tuple[Any, ...], members: list[_Part], max_size: int) -> _Rect:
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
        logger.debug("texture %s repeats %dx%d times; using its mean colour",
                     members[0].image_key, tiles_u, tiles_v)
        return _Rect(_colour_patch(_mean_colour(image) * colour), flat=True)
    w, h = image.size
    shrink = min(1.0, max_size / (w * tiles_u), max_size / (h * tiles_v))
    tile = image if shrink >= 1.0 else image.resize(
        (max(1, round(w * shrink)), max(1, round(h * shrink))), Image.Resampling.BOX)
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
    pixels = np.asarray(image.convert("RGBA").resize((16, 16), Image.Resampling.BOX),
                        dtype=np.float64)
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


def _read_cached_mesh(work: Path, spec: AssetSpec, settings: dict[str, Any]) -> TexturedMesh | None:
    meta, arrays, texture = work / "mesh.json", work / "mesh.npz", work / "atlas.png"
    if not (meta.is_file() and arrays.is_file() and texture.is_file()):
        return None
    try:
        saved = json.loads(meta.read_text())
        if saved.get("settings") != settings:
            return None
        with np.load(arrays) as data:
            vertices, faces, uv = data["vertices"], data["faces"], data["uv"]
        with Image.open(texture) as image:
            atlas = image.convert("RGBA")
    except (OSError, ValueError, KeyError) as error:
        logger.debug("%s: unreadable cache in %s (%s)", spec.name, work, error)
        return None
    return TexturedMesh(vertices, faces, uv, atlas, spec, float(saved["native_scale"]),
                        np.asarray(saved["native_center"], dtype=np.float32))


def _write_cached_mesh(work: Path, mesh: TexturedMesh, settings: dict[str, Any]) -> None:
    np.savez(work / "mesh.npz", vertices=mesh.vertices, faces=mesh.faces, uv=mesh.uv)
    mesh.texture.save(work / "atlas.png", compress_level=1)
    (work / "mesh.json").write_text(json_text({
        "settings": settings, "native_scale": mesh.native_scale,
        "native_center": mesh.native_center.tolist(), "faces": len(mesh.faces)}, indent=1))


def _file_stamp(path: Path) -> list[Any]:
    stat = path.stat()
    return [str(path), stat.st_size, int(stat.st_mtime)]


def _spec_json(spec: AssetSpec) -> dict[str, Any]:
    return {k: (str(v) if isinstance(v, Path) else
                [str(x) for x in v] if k == "texture_dirs" else
                [list(r) for r in v] if k == "native_to_canonical" else v)
            for k, v in dataclasses.asdict(spec).items()}


def _open_rgba(path: Path) -> Image.Image | None:
    if not path.is_file():
        return None
    try:
        with Image.open(path) as image:
            return image.convert("RGBA")
    except OSError as error:
        logger.warning("%s: cannot read (%s)", path, error)
        return None


def _read_text(path: Path) -> str:
    try:
        return path.read_text(errors="replace")
    except OSError:
        return ""


def _dep5_licence(copyright_text: str, path: str) -> str | None:
    """Licence of ``path`` in a machine-readable Debian copyright file (last match wins)."""
    licence = None
    for stanza in re.split(r"\n\s*\n", copyright_text):
        files = re.search(r"^Files:(.*?)(?=^\S)", stanza + "\nEnd:", re.M | re.S)
        found = re.search(r"^License:\s*(\S+)", stanza, re.M)
        patterns = files.group(1).split() if files else []
        if found and any(re.fullmatch(re.escape(p).replace(r"\*", ".*"), path) for p in patterns):
            licence = found.group(1)
    return licence
