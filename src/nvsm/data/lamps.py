"""Lamps on rendered cars: red tail lamps at the rear, pale head lamps at the front.

Real cars nearly all carry red lamps at the two rear corners and white or pale yellow ones at the
front; the racing liveries of the Debian car models do so only now and then. On the rendered
benchmark a car's front and rear, which share the cuboid's silhouette, are then told apart by
cues that do not carry over to photographs, and the commonest miss on real photos is a car read
the wrong way round (docs/real-photos.md). ``nvsm data synth --lamps`` adds the two lamp pairs to
every car mesh before rendering (:func:`add_lamps`), so that the renders teach the cue real
photos show.

Placement, in the canonical frame (front ``-y``, up ``+z``, longest extent 1): for each side
``x = +-0.62`` of the half width, a ray along ``y`` at a lamp height (rear 0.55, front 0.45 of the
height above the lowest point; about where a sedan's lamps sit) finds the body's surface; the lamp
is a small quad facing outwards there, pushed ``0.004`` off the surface. A side whose ray misses
(an open wheel, a spoiler's gap) gets no lamp. Sizes vary by a seeded factor per instance.
"""

from __future__ import annotations

import numpy as np
from PIL import Image

from nvsm.data.asset_types import TexturedMesh

TAIL_RGB = (205, 18, 22)
"""Tail lamp colour (sRGB)."""
HEAD_RGB = (238, 236, 222)
"""Head lamp colour (sRGB)."""
STRIP = 16
"""Height in texels of the colour strip appended to the atlas for the lamps."""


def first_hits(vertices: np.ndarray, faces: np.ndarray, origins: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """``(R,)`` distance along ``direction`` from each of ``origins`` ``(R, 3)`` to the first face hit
    (Moller-Trumbore, both windings), ``inf`` where the ray misses. (trimesh's ray casting needs
    rtree, which nvsm does not depend on.)"""
    tri = vertices[faces].astype(np.float64)  # (F, 3, 3)
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    d = np.asarray(direction, dtype=np.float64)
    p = np.cross(d, e2)
    det = np.einsum("fi,fi->f", e1, p)
    ok = np.abs(det) > 1e-12
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    out = np.full(len(origins), np.inf)
    for r, o in enumerate(np.asarray(origins, dtype=np.float64)):
        s = o - tri[:, 0]
        u = np.einsum("fi,fi->f", s, p) * inv
        q = np.cross(s, e1)
        v = (q @ d) * inv
        t = np.einsum("fi,fi->f", e2, q) * inv
        hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
        if hit.any():
            out[r] = t[hit].min()
    return out


def add_lamps(mesh: TexturedMesh, seed: int = 0) -> TexturedMesh:
    """A copy of a car ``mesh`` with tail and head lamp quads added (see the module docstring).

    The texture atlas gets a :data:`STRIP`-texel colour strip below it (the original texture
    coordinates are rescaled to keep pointing at the same texels); the lamps' faces sample the strip.
    ``seed`` varies the lamp sizes (a factor in 0.8-1.25).
    """
    rng = np.random.default_rng(seed)
    v = mesh.vertices.astype(np.float64)
    lo, hi = v.min(0), v.max(0)
    half_w, height = (hi[0] - lo[0]) / 2, hi[2] - lo[2]
    cx = (hi[0] + lo[0]) / 2
    w0, h0 = mesh.texture.size
    atlas = Image.new("RGBA", (w0, h0 + STRIP), (0, 0, 0, 0))
    atlas.paste(mesh.texture.convert("RGBA"), (0, 0))
    atlas.paste(Image.new("RGBA", (w0 // 2, STRIP), TAIL_RGB + (255,)), (0, h0))
    atlas.paste(Image.new("RGBA", (w0 - w0 // 2, STRIP), HEAD_RGB + (255,)), (w0 // 2, h0))
    total = h0 + STRIP
    uv = mesh.uv.astype(np.float64).copy()
    uv[:, 1] = uv[:, 1] * h0 / total + STRIP / total  # (0, 0) is the atlas' bottom-left
    strip_v = 0.5 * STRIP / total
    new_v, new_uv, new_f = [], [], []
    n0 = len(v)
    for sign, z_frac, u_col, (hw, hh) in (
        (1.0, 0.55, 0.25, (0.045, 0.018)),  # rear (+y): tail lamps, the strip's red half
        (-1.0, 0.45, 0.75, (0.040, 0.016)),  # front (-y): head lamps, its pale half
    ):
        k = float(rng.uniform(0.8, 1.25))
        z = lo[2] + z_frac * height
        xs = np.array([cx - 0.62 * half_w, cx + 0.62 * half_w])
        start = hi[1] + 0.1 if sign > 0 else lo[1] - 0.1
        origins = np.stack([xs, np.full(2, start), np.full(2, z)], 1)
        dist = first_hits(v, mesh.faces, origins, np.array([0.0, -sign, 0.0]))
        for x, t in zip(xs, dist):
            if not np.isfinite(t):
                continue
            y = start - sign * t + sign * 0.004
            base = n0 + len(new_v)
            for dx, dz in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
                new_v.append((x + dx * hw * k, y, z + dz * hh * k))
                new_uv.append((u_col, strip_v))
            new_f += [(base, base + 1, base + 2), (base, base + 2, base + 3)]
    vertices = np.concatenate([mesh.vertices, np.asarray(new_v, np.float32).reshape(-1, 3)])
    faces = np.concatenate([mesh.faces, np.asarray(new_f, mesh.faces.dtype).reshape(-1, 3)])
    uv_all = np.concatenate([uv, np.asarray(new_uv).reshape(-1, 2)]).astype(np.float32)
    return TexturedMesh(
        vertices=vertices.astype(np.float32),
        faces=faces,
        uv=uv_all,
        texture=atlas,
        spec=mesh.spec,
        native_scale=mesh.native_scale,
        native_center=mesh.native_center,
    )
