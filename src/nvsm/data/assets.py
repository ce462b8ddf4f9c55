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

import json
import logging
import math
import os
import re
import shutil
import time
import xml.etree.ElementTree as ET
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from nvsm.data.ac3d import convert_ac3d, load_parts
from nvsm.data.asset_cache import CACHE_VERSION, file_stamp, read_cached_mesh, spec_json, write_cached_mesh
from nvsm.data.asset_types import FRONT_MINUS_X, AssetError, AssetSpec, TexturedMesh
from nvsm.data.atlas import bake_atlas
from nvsm.data.gltf import GLTF_LOADER_VERSION, GltfSpec, gltf_parts
from nvsm.data.mesh_cleanup import remove_detached, remove_water_sheets, torcs_wheels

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

# native (AC3D file) axes -> canonical axes, as rows of a rotation: canonical = R @ native
_FRONT_PLUS_X: tuple[tuple[float, float, float], ...] = ((0, 0, -1), (-1, 0, 0), (0, 1, 0))


def _turned(rotation: tuple[tuple[float, float, float], ...], degrees: int) -> tuple[tuple[float, float, float], ...]:
    """``Rz(degrees) @ rotation``: turn a canonical frame about the up axis."""
    c, s = round(math.cos(math.radians(degrees))), round(math.sin(math.radians(degrees)))
    turn = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=np.float64)
    rows = turn @ np.asarray(rotation, dtype=np.float64)
    return tuple((float(r[0]), float(r[1]), float(r[2])) for r in rows)


#: Models whose front does not follow their package's convention, by ``AssetSpec.name``
#: (found on the contact sheets: these ships are modelled along AC3D's z axis, bow at -z).
_FRONT_OVERRIDES: dict[str, tuple[tuple[float, float, float], ...]] = {
    name: _turned(FRONT_MINUS_X, 90)
    for name in (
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
    "Military/MaritimePrepositioningForceShip.ac": "same ship as Civilian/Maritime-Pre-Positioning-Ship",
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
_AIRCRAFT_OBJECTS = (
    r"(?i)(prop.?(blur|disc|disk)|blur|prop\w*\.fast|shadow|flare|halo"
    r"|^chute\b|parachute|drogue)"
)
_WATER_TEXTURES = r"(?i)(wake|foam|spray|steam)"
_AIRCRAFT_TEXTURES = r"(?i)(blur|propdisc|prop_spin|spinning|flare|halo)"

# FlightGear AI "aircraft" folders that hold no aeroplane (hot-air balloons, a science-fiction
# craft, a ferry boat, a hang-glider trike, the Space Shuttle), and helper models in a folder.
_NOT_AEROPLANES = {"balloon", "bluebird", "Ferry", "flash2a", "SpaceShuttle"}
_AIRCRAFT_HELPERS = r"(?i)(light|flare|exhaust|tank|wheels|banner|toggle|halo)"


def install_instructions(categories: Iterable[str] = CATEGORIES, render: bool = True) -> str:
    """Shell commands that install what :func:`load_instance` needs for ``categories``."""
    apt = list(APT_PACKAGES["converter"])
    for category in categories:
        _check_category(category)
        apt.extend(APT_PACKAGES[category])
    if render:
        apt.extend(APT_RENDER_PACKAGES)
    pip = list(PIP_PACKAGES) + (list(PIP_RENDER_PACKAGES) if render else [])
    return "\n".join(
        [
            "apt-get update",
            "apt-get install -y --no-install-recommends " + " ".join(dict.fromkeys(apt)),
            "pip install " + " ".join(pip),
        ]
    )


def missing_requirements(categories: Iterable[str] = CATEGORIES) -> list[str]:
    """What is missing to load ``categories`` here, as human-readable lines (empty if none)."""
    missing = []
    if shutil.which("assimp") is None:
        missing.append("the 'assimp' command (Debian package assimp-utils)")
    try:
        import trimesh  # noqa: F401
    except ImportError:
        missing.append("the Python package trimesh (pip install trimesh)")
    roots = {
        "car": TORCS_DIR / "cars",
        "aeroplane": FLIGHTGEAR_DIR / "AI" / "Aircraft",
        "boat": FLIGHTGEAR_DIR / "Models" / "Maritime",
    }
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
        logger.warning(
            "no %s models found; install: %s",
            category,
            install_instructions([category], render=False).replace("\n", "; "),
        )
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
        specs.append(
            AssetSpec(
                category="car",
                name=f"torcs/{car_dir.name}",
                package="torcs-data",
                path=model,
                licence=_LICENCES["torcs-data:free-art" if licence == "Free-Art-License" else "torcs-data"],
                texture_dirs=(car_dir, root / "data" / "textures"),
                native_to_canonical=_FRONT_OVERRIDES.get(f"torcs/{car_dir.name}", _FRONT_PLUS_X),
                drop_objects=r"(?i)shadow",
                wheels_xml=xml if xml.is_file() else None,
            )
        )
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
        chosen: Sequence[Path | None] = liveries if all_liveries and liveries else [_default_livery(liveries)]
        for livery in chosen:
            name = f"fgai/{type_dir.name}" + (f"/{livery.name}" if all_liveries and livery else "")
            dirs = tuple(
                d
                for d in (livery, type_dir / "Textures", model.parent / "Textures", model.parent / "Liveries", type_dir)
                if d is not None
            )
            specs.append(
                AssetSpec(
                    category="aeroplane",
                    name=name,
                    package="flightgear-data-ai",
                    path=model,
                    licence=_LICENCES["flightgear-data-ai"],
                    texture_dirs=dirs,
                    texture_root=aircraft,
                    native_to_canonical=_FRONT_OVERRIDES.get(name, FRONT_MINUS_X),
                    drop_objects=_AIRCRAFT_OBJECTS,
                    drop_textures=_AIRCRAFT_TEXTURES,
                )
            )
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
    models = [
        p
        for p in [*type_dir.glob("*.ac"), *(type_dir / "Models").glob("*.ac")]
        if not re.search(_AIRCRAFT_HELPERS, p.stem)
    ]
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
        specs.append(
            AssetSpec(
                category="boat",
                name=name,
                package="flightgear-data-models",
                path=model,
                licence=_LICENCES["flightgear-data-models"],
                texture_dirs=(model.parent, maritime / "Civilian", maritime / "Military"),
                texture_root=root / "Models",
                native_to_canonical=_FRONT_OVERRIDES.get(name, FRONT_MINUS_X),
                drop_objects=_WATER_OBJECTS,
                drop_textures=_WATER_TEXTURES,
                remove_water_sheets=True,
            )
        )
    return specs


# ---------------------------------------------------------------------------- loading


def _cache_settings(spec: AssetSpec, max_texture_size: int, max_atlas_size: int) -> dict[str, Any]:
    """What a cached mesh of ``spec`` must have been made with to be reused (its ``mesh.json``)."""
    settings = {
        "version": CACHE_VERSION,
        "source": file_stamp(spec.path),
        "spec": spec_json(spec),
        "max_texture_size": max_texture_size,
        "max_atlas_size": max_atlas_size,
    }
    if isinstance(spec, GltfSpec):  # its own version: bumping it leaves the cached TORCS meshes alone
        settings["gltf_loader"] = GLTF_LOADER_VERSION
        settings = json.loads(json.dumps(settings))  # as read back from mesh.json (tuples become lists)
    return settings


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
    settings = _cache_settings(spec, max_texture_size, max_atlas_size)
    if not refresh:
        cached = read_cached_mesh(work, spec, settings)
        if cached is not None:
            return cached

    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    if isinstance(spec, GltfSpec):  # glTF/GLB/OBJ car models: rotated as their part names say
        parts = gltf_parts(spec)
        timings["load_gltf"] = time.perf_counter() - t0
        t2 = time.perf_counter()
    else:
        table = convert_ac3d(spec, work, refresh=refresh, timings=timings)
        t1 = time.perf_counter()
        parts = load_parts(work, table, spec)
        timings["load_obj"] = time.perf_counter() - t1
        t2 = time.perf_counter()
        rotation = np.asarray(spec.native_to_canonical, dtype=np.float64)
        for part in parts:
            part.vertices = part.vertices @ rotation.T
    if spec.remove_water_sheets:
        parts = remove_water_sheets(parts, spec)
    parts = remove_detached(parts, spec)
    if spec.wheels_xml is not None:
        parts += torcs_wheels(spec, parts, rotation)
    parts = [p for p in parts if len(p.faces)]
    if not parts:
        raise AssetError(f"{spec.path}: no drawable triangles after conversion")
    vertices, faces, uv, atlas = bake_atlas(parts, max_texture_size, max_atlas_size)
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    centre, extent = (lo + hi) / 2.0, float((hi - lo).max())
    if not extent > 0:
        raise AssetError(f"{spec.path}: degenerate geometry (zero extent)")
    mesh = TexturedMesh(
        vertices=((vertices - centre) / extent).astype(np.float32),
        faces=faces.astype(np.int64),
        uv=uv.astype(np.float32),
        texture=atlas,
        spec=spec,
        native_scale=extent,
        native_center=centre.astype(np.float32),
        timings=timings,
    )
    timings["assemble"] = time.perf_counter() - t2
    write_cached_mesh(work, mesh, settings)
    timings["total"] = time.perf_counter() - t0
    logger.debug("%s: %d faces, %s", spec.name, len(mesh.faces), ", ".join(f"{k} {v:.2f}s" for k, v in timings.items()))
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
