"""Geometry clean-up (step 4 of :func:`nvsm.data.assets.load_instance`): wake and sea sheets of
ships, parts floating far from the body, and the four wheels TORCS cars get from their ``<car>.xml``."""

from __future__ import annotations

import logging
import xml.etree.ElementTree as ET

import numpy as np
from PIL import Image

from nvsm.data.asset_types import AssetSpec, Part, open_rgba

logger = logging.getLogger(__name__)


def remove_water_sheets(parts: list[Part], spec: AssetSpec) -> list[Part]:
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
                logger.info(
                    "%s: removed water sheet %r (%.0f x %.0f, reaches %.1f beyond)",
                    spec.path,
                    part.label,
                    extent[0],
                    extent[1],
                    beyond,
                )
                continue
        kept.append(part)
    return kept


def remove_detached(parts: list[Part], spec: AssetSpec, gap: float = 0.05, max_share: float = 0.05) -> list[Part]:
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

    touching = np.all((lo[:, None] - margin <= hi[None]) & (lo[None] <= hi[:, None] + margin), axis=2)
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
            logger.info("%s: removed detached part %r (%d faces)", spec.path, part.label, len(part.faces))
            continue
        kept.append(part)
    return kept


def torcs_wheels(spec: AssetSpec, parts: list[Part], rotation: np.ndarray) -> list[Part]:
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
    wheel_image = open_rgba(spec.path.parent / "tex-wheel.rgb")
    wheels = []
    for axle, sides in (
        ("Front Axle", ("Front Right Wheel", "Front Left Wheel")),
        ("Rear Axle", ("Rear Right Wheel", "Rear Left Wheel")),
    ):
        for side in sides:
            try:
                x = number(axle, "xpos")
                y = number(side, "ypos")
                radius = number(side, "rim diameter") / 2 + number(side, "tire width") * number(
                    side, "tire height-width ratio"
                )
                width = number(side, "tire width")
                ride = number(side, "ride height", 0.1)
            except (KeyError, ValueError) as error:
                logger.warning("%s: wheel %r incomplete (%s); skipped", spec.wheels_xml, side, error)
                continue
            centre = to_canonical @ np.array([x, y, 0.0])
            centre[2] = floor_z - ride + radius
            axis = to_canonical @ np.array([0.0, 1.0, 0.0])
            wheels += _cylinder(centre, axis, radius, width, wheel_image, f"wheel {side}")
    return wheels


def _cylinder(
    centre: np.ndarray,
    axis: np.ndarray,
    radius: float,
    width: float,
    side_image: Image.Image | None,
    label: str,
    segments: int = 24,
) -> list[Part]:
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
    tread_faces = np.concatenate(
        [np.stack([k, nxt, segments + nxt], 1), np.stack([k, segments + nxt, segments + k], 1)]
    )
    tread = Part(np.concatenate([outer, inner]), tread_faces, None, None, None, (0.06, 0.06, 0.06), label)
    # sides: a fan around the centre, uv in the top-left quarter of TORCS' wheel texture
    side_vertices: list[np.ndarray] = []
    side_faces: list[np.ndarray] = []
    side_uv: list[np.ndarray] = []
    for sign, rim in ((1, outer), (-1, inner)):
        base = len(side_vertices) * (segments + 1)
        side_vertices.append(np.concatenate([(centre + sign * half)[None], rim]))
        fan = np.stack([np.full(segments, base), base + 1 + k, base + 1 + nxt], 1)
        side_faces.append(fan if sign > 0 else fan[:, ::-1])
        side_uv.append(
            np.concatenate([[[0.25, 0.75]], np.stack([0.25 + 0.245 * np.cos(angle), 0.75 + 0.245 * np.sin(angle)], 1)])
        )
    sides = Part(
        np.concatenate(side_vertices),
        np.concatenate(side_faces),
        np.concatenate(side_uv) if side_image is not None else None,
        side_image,
        "tex-wheel" if side_image is not None else None,
        (1.0, 1.0, 1.0) if side_image is not None else (0.45, 0.45, 0.45),
        label,
    )
    return [tread, sides]


# ------------------------------------------------------------------------ texture atlas
