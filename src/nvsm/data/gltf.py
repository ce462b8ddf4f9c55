"""Car models in glTF/GLB (and textured OBJ) files, brought into the canonical frame of
:mod:`nvsm.data.assets` from what the files say (:func:`gltf_parts`).

Loading: ``trimesh.load(path, force="scene")``; every geometry node becomes one :class:`Part`
(node transforms applied) labelled ``"<node>|<material>"``. A PBR material's base-colour texture
and factor give the part's texture and colour; a transparent material (glTF ``BLEND``/``MASK``,
glass) is made opaque, its colour laid over a dark interior. With ``paint_by_material`` (the
OpenMATERIAL models, whose base colours are all white) each part gets the colour its material name
says (:func:`material_paint`).

Frame (:func:`decide_frame`): up is the file's ``up`` axis (glTF: ``+y``); the length axis is the
longer horizontal extent; the front is the end that the part names point to: rear words (``back``,
``rear``, ``tail``, ``brake``, ``BL``/``BR``) and red lamp materials (``light_red_back``,
``lights.red``, ``Plastic_Red``) against front words (``front``, ``head``, ``FL``/``FR``) and clear
head lamps (``Plastic_Clear``). Where the names say nothing the source's documented front
(``front_hint``, read from the source's own code, e.g. MetaDrive's ``vehicle_type.py``) is used and
logged; where they contradict it, or where there is neither, :class:`AssetError` is raised. Parts
named ``left``/``right`` (``wheel-front-left``, ``Tire_FL``) must then land on ``+x``/``-x``: a model
that would need a mirroring is refused. The rotation rows are ``(left, -front, up)`` with
``left = up x front``, so the result is always a proper rotation.
"""

from __future__ import annotations

import dataclasses
import logging
import re
from pathlib import Path

import numpy as np
from PIL import Image

from nvsm.data.asset_types import AssetError, AssetSpec, Part
from nvsm.data.mesh_cleanup import remove_detached

logger = logging.getLogger(__name__)

Vec3 = tuple[float, float, float]

#: Bump when this loader's output changes, so that cached glTF/OBJ meshes are rebuilt.
GLTF_LOADER_VERSION = 3


@dataclasses.dataclass(frozen=True)
class GltfSpec(AssetSpec):
    """A car model read with trimesh (glTF, GLB or textured OBJ) rather than through AC3D.

    Attributes (beyond :class:`AssetSpec`):
        source: the car-model source (``metadrive``, ``smarts``, ``kenney``, ``openmaterial``,
            ``trigger-rally``), see :mod:`nvsm.data.car_models`.
        up: the native up axis (glTF's ``+y``).
        front_hint: the native front direction the source's own code documents, used only where
            the part names say nothing; ``None``: the names must tell.
        wheels: extra wheel meshes ``(file, anchor (native axes), scale, label)``: the scaled
            mesh's bounding box is centred on the anchor across and along, its bottom at the
            anchor's height; a negative scale is the point inversion MetaDrive applies to its left
            tyres; ``label`` (``"wheel front"``, ``"wheel back"``) names the end it sits at.
        body_scale, body_offset: the body file's vertices become ``v * body_scale + body_offset``.
        texture: the image for body parts that have texture coordinates but whose material names
            no image (Trigger Rally's OBJ files name materials their MTL files lack).
        paint_by_material: colour every part by its material name (:func:`material_paint`).
        url: where a user gets the files.
    """

    source: str = ""
    up: Vec3 = (0.0, 1.0, 0.0)
    front_hint: Vec3 | None = None
    wheels: tuple[tuple[str, Vec3, float, str], ...] = ()
    paint_by_material: bool = False
    body_scale: float = 1.0
    body_offset: Vec3 = (0.0, 0.0, 0.0)
    texture: str | None = None
    url: str = ""


# ------------------------------------------------------------------------------ loading


def scene_parts(path: Path | str, *, paint_by_material: bool = False, texture: str | None = None) -> list[Part]:
    """One :class:`Part` per geometry node of ``path`` (native axes, node transforms applied);
    ``texture``: the image for parts with texture coordinates and no image of their own (or only
    trimesh's 2x2 stand-in for a material its MTL file lacks), shown as it is."""
    import trimesh

    try:
        scene = trimesh.load(str(path), force="scene")
    except Exception as error:  # trimesh raises many kinds
        raise AssetError(f"{path}: cannot load with trimesh ({error})") from error
    parts: list[Part] = []
    for node in scene.graph.nodes_geometry:
        transform, geometry_name = scene.graph[node]
        geometry = scene.geometry[geometry_name]
        if not isinstance(geometry, trimesh.Trimesh) or not len(geometry.faces):
            continue
        vertices = trimesh.transform_points(np.asarray(geometry.vertices, dtype=np.float64), transform)
        material = getattr(geometry.visual, "material", None)
        name = str(getattr(material, "name", None) or "")
        uv, image, colour = _appearance(geometry.visual, material)
        placeholder = image is None or max(image.size) < 4  # trimesh's 2x2 stand-in for a material not found
        if placeholder and texture is not None and getattr(geometry.visual, "uv", None) is not None:
            with Image.open(texture) as fallback:
                image = fallback.convert("RGBA")
            uv, colour = np.asarray(geometry.visual.uv, dtype=np.float64), (1.0, 1.0, 1.0)
        if paint_by_material:
            uv, image, colour = None, None, material_paint(name)
        parts.append(
            Part(
                vertices=vertices,
                faces=np.asarray(geometry.faces, dtype=np.int64),
                uv=uv,
                image=image,
                image_key=None if image is None else f"{path}:{name}:{id(image)}",
                colour=colour,
                label=f"{node}|{name}",
            )
        )
    if not parts:
        raise AssetError(f"{path}: no triangles")
    return parts


_DARK_INTERIOR = np.array([0.08, 0.09, 0.10])


def _appearance(visual, material) -> tuple[np.ndarray | None, Image.Image | None, tuple[float, float, float]]:
    """(uv, RGBA image, colour) of a trimesh visual; transparent materials become opaque, laid over a dark
    interior (the shader discards alpha < 0.5, which would show a car's inside through its glass)."""
    factor = getattr(material, "baseColorFactor", None)
    if factor is None:
        factor = getattr(material, "diffuse", None)
    rgba = np.asarray(factor if factor is not None else (255, 255, 255, 255), dtype=np.float64).reshape(-1)
    rgba = rgba / 255.0 if rgba.max() > 1.0 else rgba
    rgba = np.concatenate([rgba, np.ones(4)])[:4] if len(rgba) < 4 else rgba[:4]
    image = getattr(material, "baseColorTexture", None)
    if image is None:
        image = getattr(material, "image", None)
    uv = getattr(visual, "uv", None)
    if visual.kind == "vertex" and getattr(visual, "vertex_colors", None) is not None:
        rgba = np.asarray(visual.vertex_colors, dtype=np.float64).mean(0) / 255.0
    transparent = str(getattr(material, "alphaMode", "") or "").upper() in ("BLEND", "MASK")
    if image is not None and uv is not None:
        pixels = np.asarray(image.convert("RGBA"), dtype=np.float64)
        if transparent:
            a = pixels[..., 3:] / 255.0 * rgba[3]
            pixels[..., :3] = pixels[..., :3] * a + _DARK_INTERIOR * 255.0 * (1 - a) / np.maximum(rgba[:3], 1e-3)
        pixels[..., 3] = 255.0
        image = Image.fromarray(np.clip(np.rint(pixels), 0, 255).astype(np.uint8), "RGBA")
        return np.asarray(uv, dtype=np.float64), image, tuple(float(c) for c in rgba[:3])
    colour = rgba[:3] * rgba[3] + _DARK_INTERIOR * (1 - rgba[3]) if transparent else rgba[:3]
    return None, None, tuple(float(c) for c in colour)


#: Material-name words -> sRGB colour (0-1), for models whose base colours say nothing
#: (OpenMATERIAL's are all white). The first matching entry wins.
PAINT: tuple[tuple[str, Vec3], ...] = (
    (r"glass|window", (0.10, 0.12, 0.14)),
    (r"plastic_?red|light.*red|red.*(light|lamp|lens)", (0.80, 0.06, 0.07)),
    (r"plastic_?clear|clear", (0.93, 0.93, 0.88)),
    (r"orange", (0.95, 0.50, 0.05)),
    (r"chrome|metal|steel", (0.72, 0.73, 0.76)),
    (r"number|plate", (0.92, 0.92, 0.90)),
    (r"rubber|tire|tyre|black", (0.06, 0.06, 0.06)),
    (r"red", (0.62, 0.07, 0.08)),
    (r"blue", (0.12, 0.25, 0.55)),
    (r"grey|gray|silver", (0.55, 0.56, 0.58)),
    (r"sand|beige", (0.76, 0.68, 0.52)),
    (r"wood|brown", (0.35, 0.22, 0.12)),
    (r"white", (0.92, 0.92, 0.92)),
    (r"green", (0.15, 0.45, 0.20)),
    (r"yellow", (0.90, 0.80, 0.15)),
    (r"dark", (0.15, 0.15, 0.15)),
)
_UNNAMED_PAINT: Vec3 = (0.5, 0.5, 0.5)


def material_paint(name: str) -> Vec3:
    """The colour a material's name says (:data:`PAINT`), mid grey (logged) when it says none."""
    for pattern, colour in PAINT:
        if re.search(pattern, name, re.I):
            return colour
    logger.info("material %r names no colour: painted grey", name)
    return _UNNAMED_PAINT


def wheel_parts(spec: GltfSpec) -> list[Part]:
    """The spec's extra wheel meshes, each scaled and placed at its anchor (native axes; see
    :class:`GltfSpec`), labelled ``"<the spec's label>|<material>"``."""
    out: list[Part] = []
    up = int(np.argmax(np.abs(spec.up)))
    for path, anchor, scale, label in spec.wheels:
        parts = remove_detached(scene_parts(path, paint_by_material=spec.paint_by_material), spec)
        # MetaDrive's left tyres: the right tyre scaled by -1 (a point inversion)
        verts = [p.vertices * scale for p in parts]
        allv = np.concatenate(verts)
        lo, hi = allv.min(0), allv.max(0)
        shift = np.asarray(anchor, dtype=np.float64) - (lo + hi) / 2
        shift[up] = anchor[up] - lo[up]
        for part, v in zip(parts, verts, strict=True):
            out.append(dataclasses.replace(part, vertices=v + shift, label=f"{label}|{part.label.split('|')[-1]}"))
    return out


# -------------------------------------------------------------------------------- frame

_REAR_WORDS = {"back", "rear", "tail", "taillight", "taillights", "brake", "bl", "br"}
_FRONT_WORDS = {"front", "head", "headlight", "headlights", "headlamp", "fl", "fr"}
_RED_LAMP = re.compile(r"(?i)(plastic_?red|lights?[._ ]?red|red[._ ]?(light|lamp|lens))")
_CLEAR_LAMP = re.compile(r"(?i)plastic_?clear")


def _words(label: str) -> set[str]:
    spaced = re.sub(r"([a-z])([A-Z])", r"\1 \2", label)
    return {w.lower() for w in re.split(r"[^A-Za-z]+", spaced) if w}


def end_tag(label: str) -> str | None:
    """``"rear"``, ``"front"`` or ``None``: which end of a car a part's ``node|material`` label names."""
    words = _words(label)
    rear = bool(words & _REAR_WORDS) or bool(_RED_LAMP.search(label))
    front = bool(words & _FRONT_WORDS) or bool(_CLEAR_LAMP.search(label))
    if rear == front:
        return None
    return "rear" if rear else "front"


def side_tag(label: str) -> str | None:
    """``"left"``, ``"right"`` or ``None`` from the words of a part's node name (before ``|``)."""
    words = _words(label.split("|", 1)[0])
    left = bool(words & {"left", "fl", "bl"})
    right = bool(words & {"right", "fr", "br"})
    return None if left == right else ("left" if left else "right")


def frame_rows(up: np.ndarray, front: np.ndarray) -> np.ndarray:
    """Rotation (rows ``left, -front, up``) from native axes to canonical ones; ``left = up x front``."""
    up = up / np.linalg.norm(up)
    front = front - up * float(front @ up)
    front = front / np.linalg.norm(front)
    return np.stack([np.cross(up, front), -front, up])


def decide_frame(parts: list[Part], spec: GltfSpec) -> np.ndarray:
    """The native -> canonical rotation of a car model (see the module docstring).

    Raises:
        AssetError: the names contradict the source's front, neither tells the front, or the
            left/right names need a mirroring.
    """
    up = np.asarray(spec.up, dtype=np.float64)
    allv = np.concatenate([p.vertices for p in parts])
    lo, hi = allv.min(0), allv.max(0)
    horizontal = [i for i in range(3) if abs(up[i]) < 0.5]
    length_axis = max(horizontal, key=lambda i: hi[i] - lo[i])
    up_axis = int(np.argmax(np.abs(up)))
    if hi[up_axis] - lo[up_axis] >= hi[length_axis] - lo[length_axis]:
        raise AssetError(f"{spec.path}: taller along the up axis {up_axis} than long: not a car in these axes")
    wheels = [p.vertices for p in parts if re.search(r"(?i)wheel|tire|tyre", p.label.split("|")[0])]
    if wheels and float(np.concatenate(wheels)[:, up_axis].mean() * np.sign(up[up_axis])) > float(
        (lo[up_axis] + hi[up_axis]) / 2 * np.sign(up[up_axis])
    ):
        raise AssetError(f"{spec.path}: its wheels sit in the upper half along the up axis {up_axis}: upside down?")
    axis = np.zeros(3)
    axis[length_axis] = 1.0
    centre = (lo + hi) / 2
    ends: dict[str, list[float]] = {"front": [], "rear": []}
    for p in parts:
        tag = end_tag(p.label)
        if tag is not None:
            ends[tag].append(float((p.vertices.min(0) + p.vertices.max(0))[length_axis] / 2))
    if ends["front"] and ends["rear"]:
        sign = np.sign(np.mean(ends["front"]) - np.mean(ends["rear"]))
    elif ends["rear"] or ends["front"]:
        tag = "front" if ends["front"] else "rear"
        sign = np.sign(np.mean(ends[tag]) - centre[length_axis]) * (1 if tag == "front" else -1)
    else:
        sign = 0.0
    if spec.front_hint is not None:
        hint = float(np.sign(np.asarray(spec.front_hint) @ axis))
        if sign == 0:
            logger.info("%s: no part names a front or back; front from the source's convention", spec.path)
            sign = hint
        elif sign != hint:
            raise AssetError(
                f"{spec.path}: its part names put the front at {'+' if sign > 0 else '-'}axis {length_axis}, "
                "the source's convention at the other end"
            )
    if sign == 0:
        raise AssetError(f"{spec.path}: no part name tells the front from the back (lamps, wheels) and no convention")
    rows = frame_rows(up, axis * sign)
    _check_sides(parts, rows, spec)
    n_front, n_rear = len(ends["front"]), len(ends["rear"])
    logger.debug("%s: front %+d axis %d (%d front, %d rear parts)", spec.path, sign, length_axis, n_front, n_rear)
    return rows


def _check_sides(parts: list[Part], rows: np.ndarray, spec: AssetSpec) -> None:
    """Parts named left must land on canonical +x, right on -x; otherwise the model is mirrored."""
    votes = []
    for p in parts:
        tag = side_tag(p.label)
        if tag is not None:
            x = float(((p.vertices.min(0) + p.vertices.max(0)) / 2) @ rows[0])
            votes.append(np.sign(x) * (1 if tag == "left" else -1))
    if votes and float(np.mean(votes)) < 0:
        raise AssetError(f"{spec.path}: its left/right part names need a mirroring to reach the canonical frame")


def gltf_parts(spec: GltfSpec) -> list[Part]:
    """The model's parts and wheels, rotated into the canonical frame (not yet centred or scaled)."""
    parts = scene_parts(spec.path, paint_by_material=spec.paint_by_material, texture=spec.texture)
    if spec.body_scale != 1.0 or any(spec.body_offset):
        offset = np.asarray(spec.body_offset, dtype=np.float64)
        parts = [dataclasses.replace(p, vertices=p.vertices * spec.body_scale + offset) for p in parts]
    parts += wheel_parts(spec)
    rows = decide_frame(parts, spec)
    return [dataclasses.replace(p, vertices=p.vertices @ rows.T) for p in parts]
