"""Parametric vehicles: the clearly labelled fallback when the Debian 3D models are unavailable.

Each instance is a few coloured boxes and cylinders (car: body, cabin, four wheels; aeroplane:
fuselage, wings, tailplane, fin; boat: hull, deck house, mast) with seeded random proportions and
colours, in the canonical frame of :mod:`nvsm.data.assets` (z up, front toward -y, longest extent 1).
Datasets built from them carry ``source = "procedural"`` and are never reported as the benchmark.
"""

from __future__ import annotations

import math
import zlib

import numpy as np
from PIL import Image

from nvsm.data.assets import AssetSpec, TexturedMesh

N_INSTANCES = 12


def _box(lo, hi):
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    c = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
    v = lo + c * (hi - lo)
    f = np.array(
        [
            [0, 1, 3],
            [0, 3, 2],
            [4, 6, 7],
            [4, 7, 5],
            [0, 4, 5],
            [0, 5, 1],
            [2, 3, 7],
            [2, 7, 6],
            [0, 2, 6],
            [0, 6, 4],
            [1, 5, 7],
            [1, 7, 3],
        ]
    )
    return v, f


def _cylinder(centre, axis: int, radius: float, length: float, n: int = 16):
    t = np.linspace(0, 2 * math.pi, n, endpoint=False)
    ring = np.stack([np.cos(t) * radius, np.sin(t) * radius], 1)
    v = []
    for s in (-length / 2, length / 2):
        p = np.zeros((n, 3))
        other = [a for a in range(3) if a != axis]
        p[:, other[0]], p[:, other[1]], p[:, axis] = ring[:, 0], ring[:, 1], s
        v.append(p)
    v = np.concatenate(v + [np.zeros((2, 3))]) + np.asarray(centre, float)
    v[2 * n, axis] += -length / 2
    v[2 * n + 1, axis] += length / 2
    f = []
    for i in range(n):
        j = (i + 1) % n
        f += [[i, j, n + j], [i, n + j, n + i], [2 * n, j, i], [2 * n + 1, n + i, n + j]]
    return v, np.array(f)


def _instance_parts(category: str, rng: np.random.Generator):
    parts = []
    if category == "car":
        L, W, H = 1.0, rng.uniform(0.38, 0.46), rng.uniform(0.18, 0.26)
        parts.append(_box([-W / 2, -L / 2, 0.08], [W / 2, L / 2, 0.08 + H]))
        cl = rng.uniform(0.4, 0.6)
        cy = rng.uniform(-0.1, 0.15)
        parts.append(
            _box([-W / 2 * 0.9, cy - cl / 2, 0.08 + H], [W / 2 * 0.9, cy + cl / 2, 0.08 + H + rng.uniform(0.1, 0.16)])
        )
        r = rng.uniform(0.07, 0.1)
        for x in (-W / 2, W / 2):
            for y in (-0.32, 0.32):
                parts.append(_cylinder([x, y, r], 0, r, 0.08))
    elif category == "aeroplane":
        L = 1.0
        span = rng.uniform(0.8, 1.0)
        rf = rng.uniform(0.05, 0.08)
        parts.append(_cylinder([0, 0, 0], 1, rf, L))
        wy = rng.uniform(-0.15, 0.05)
        parts.append(_box([-span / 2, wy - 0.08, -0.015], [span / 2, wy + 0.08, 0.015]))
        parts.append(_box([-0.18, 0.38, -0.01], [0.18, 0.46, 0.01]))
        parts.append(_box([-0.01, 0.36, 0], [0.01, 0.48, rng.uniform(0.12, 0.2)]))
    elif category == "boat":
        L, W = 1.0, rng.uniform(0.2, 0.3)
        parts.append(_box([-W / 2, -L / 2, 0], [W / 2, L / 2, rng.uniform(0.08, 0.12)]))
        parts.append(_box([-W / 3, -0.05, 0.1], [W / 3, rng.uniform(0.15, 0.35), rng.uniform(0.2, 0.3)]))
        parts.append(_box([-0.01, -0.2, 0.1], [0.01, -0.18, rng.uniform(0.3, 0.5)]))
    else:
        raise ValueError(f"category: no procedural model for {category!r}")
    return parts


def procedural_instances(category: str, n: int = N_INSTANCES, seed: int = 0) -> list[TexturedMesh]:
    """``n`` seeded parametric instances of a category, normalised like the Debian assets."""
    out = []
    for i in range(n):
        rng = np.random.default_rng([seed, i, zlib.crc32(category.encode())])
        parts = _instance_parts(category, rng)
        k = len(parts)
        colours = (rng.uniform(0.1, 0.95, (k, 3)) * 255).astype(np.uint8)
        tex = np.repeat(colours[None], 4, axis=0).repeat(4, axis=1)  # (4, 4k, 3)
        verts, faces, uvs = [], [], []
        off = 0
        for j, (v, f) in enumerate(parts):
            verts.append(v)
            faces.append(f + off)
            uvs.append(np.tile([(j * 4 + 2) / (4 * k), 0.5], (len(v), 1)))
            off += len(v)
        v = np.concatenate(verts)
        lo, hi = v.min(0), v.max(0)
        v = (v - (lo + hi) / 2) / (hi - lo).max()
        spec = AssetSpec(
            category=category,
            name=f"procedural/{category}{i:02d}",
            package="none",
            path=None,
            licence="MIT (generated)",
        )  # type: ignore[arg-type]
        out.append(
            TexturedMesh(
                vertices=v.astype(np.float32),
                faces=np.concatenate(faces).astype(np.int64),
                uv=np.concatenate(uvs).astype(np.float32),
                texture=Image.fromarray(np.concatenate([tex, np.full((4, 4 * k, 1), 255, np.uint8)], -1), "RGBA"),
                spec=spec,
                native_scale=1.0,
                native_center=np.zeros(3),
            )
        )
    return out
