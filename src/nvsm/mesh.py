"""The neural cuboid: a closed box of six gridded faces whose vertices carry features.

NeMo and NVSM represent every object category by one cuboid (NeMo's ``CreateCuboidMesh.py``,
``--mesh_d single``), sized per category and gridded so that it has about ``R = 1000`` vertices:

* the box spans ``x_range x y_range x z_range`` in the object frame (PASCAL3D+: z up, front ``-y``);
* the grid edge is ``e = sqrt(A / R)`` for surface area ``A``; each axis of extent ``L`` gets
  ``int(L / e + 1)`` samples (``linspace``), so the spacing is at least ``e``;
* each of the six faces is its own regular grid sheet: vertices on the box's edges and corners are
  **duplicated** (one copy per sheet), as in NeMo, so each sheet's features are independent;
* each grid cell is split into two triangles; all triangles wind counter-clockwise seen from outside
  (outward normals).

A unit cube with ``R = 1000`` gives 13 samples per axis, 1014 vertices and 1728 faces (NeMo's count).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from nvsm.geometry import project_points
from nvsm.render import get_rasterizer

Range = tuple[float, float]

CATEGORY_DIMENSIONS: dict[str, tuple[Range, Range, Range]] = {
    # Approximate boxes in PASCAL3D+-like units (longest extent about 1), z up, front -y.
    # They are defaults only: pass the category's CAD models to `cuboid_dimensions_from_points`
    # (the data commands do) to get the exact 99%-coverage box.
    "car": ((-0.22, 0.22), (-0.5, 0.5), (-0.16, 0.16)),
    "aeroplane": ((-0.5, 0.5), (-0.45, 0.45), (-0.15, 0.15)),
    "boat": ((-0.16, 0.16), (-0.5, 0.5), (-0.2, 0.2)),
    "bus": ((-0.18, 0.18), (-0.5, 0.5), (-0.22, 0.22)),
    "bicycle": ((-0.1, 0.1), (-0.5, 0.5), (-0.3, 0.3)),
    "motorbike": ((-0.12, 0.12), (-0.5, 0.5), (-0.3, 0.3)),
}
"""Default per-category cuboid ranges ``(x_range, y_range, z_range)``."""


@dataclass
class CuboidMesh:
    """A cuboid triangle mesh.

    Attributes:
        vertices: ``(V, 3)`` float32 positions in the object frame.
        faces: ``(F, 3)`` int64 vertex indices, counter-clockwise seen from outside.
        ranges: the box ``((x0, x1), (y0, y1), (z0, z1))``.
        sheet: ``(V,)`` int64, which of the six faces (0..5: -x, +x, -y, +y, -z, +z) each vertex lies on.
        n_target: the target vertex count it was built with.
    """

    vertices: torch.Tensor
    faces: torch.Tensor
    ranges: tuple[Range, Range, Range]
    sheet: torch.Tensor
    n_target: int = 1000

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])

    def to(self, device: torch.device | str) -> CuboidMesh:
        return CuboidMesh(
            self.vertices.to(device), self.faces.to(device), self.ranges, self.sheet.to(device), self.n_target
        )

    def to_dict(self) -> dict:
        """A JSON-friendly description from which :func:`make_cuboid` rebuilds the same mesh."""
        return {"ranges": [list(r) for r in self.ranges], "n_target": self.n_target}

    @staticmethod
    def from_dict(d: dict) -> CuboidMesh:
        return make_cuboid(*[tuple(r) for r in d["ranges"]], n_vertices=int(d["n_target"]))


def _check_range(r: Sequence[float], name: str) -> Range:
    if len(r) != 2 or not all(math.isfinite(float(x)) for x in r) or not float(r[1]) > float(r[0]):
        raise ValueError(f"{name}: expected (low, high) with high > low, got {tuple(r)}")
    return float(r[0]), float(r[1])


def make_cuboid(
    x_range: Sequence[float], y_range: Sequence[float], z_range: Sequence[float], n_vertices: int = 1000
) -> CuboidMesh:
    """Build the gridded cuboid of NeMo's ``meshelize`` (see the module docstring).

    Args:
        x_range, y_range, z_range: ``(low, high)`` extents of the box.
        n_vertices: the target vertex count ``R`` (the result is close to it, usually slightly above).

    Returns:
        A :class:`CuboidMesh`.

    Raises:
        ValueError: empty or inverted ranges, or ``n_vertices < 8``.
    """
    ranges = (_check_range(x_range, "x_range"), _check_range(y_range, "y_range"), _check_range(z_range, "z_range"))
    if n_vertices < 8:
        raise ValueError(f"n_vertices: need at least 8, got {n_vertices}")
    ext = [hi - lo for lo, hi in ranges]
    area = 2 * (ext[0] * ext[1] + ext[1] * ext[2] + ext[0] * ext[2])
    edge = math.sqrt(area / n_vertices)
    n = [max(2, int(e / edge + 1)) for e in ext]
    axes = [np.linspace(lo, hi, k) for (lo, hi), k in zip(ranges, n)]

    verts: list[np.ndarray] = []
    faces: list[np.ndarray] = []
    sheets: list[np.ndarray] = []
    offset = 0
    # for a face normal to axis k, the in-plane axes (i, j) make (i, j, k) a cyclic (right-handed) triple
    for k in range(3):
        i, j = (k + 1) % 3, (k + 2) % 3
        gi, gj = np.meshgrid(axes[i], axes[j], indexing="ij")  # (n_i, n_j)
        ni, nj = gi.shape
        for side in (0, 1):
            p = np.zeros((ni, nj, 3))
            p[..., i], p[..., j], p[..., k] = gi, gj, ranges[k][side]
            idx = np.arange(ni * nj).reshape(ni, nj) + offset
            a, b_, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]  # a -> b along i, a -> d along j
            if side == 1:  # outward +e_k = e_i x e_j: counter-clockwise order a, b, c
                tris = np.concatenate([np.stack([a, b_, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
            else:
                tris = np.concatenate([np.stack([a, c, b_], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])
            verts.append(p.reshape(-1, 3))
            faces.append(tris)
            sheets.append(np.full(ni * nj, 2 * k + side))
            offset += ni * nj
    mesh = CuboidMesh(
        vertices=torch.from_numpy(np.concatenate(verts)).float(),
        faces=torch.from_numpy(np.concatenate(faces)).long(),
        ranges=ranges,
        sheet=torch.from_numpy(np.concatenate(sheets)).long(),
        n_target=int(n_vertices),
    )
    return mesh


def shortest_interval(values: np.ndarray, coverage: float = 0.99) -> Range:
    """The shortest interval holding ``coverage`` of the values (NeMo's ``linear_coverage``)."""
    v = np.sort(np.asarray(values, dtype=np.float64).reshape(-1))
    if v.size < 2:
        raise ValueError(f"values: need at least 2 values, got {v.size}")
    if not 0 < coverage <= 1:
        raise ValueError(f"coverage: must lie in (0, 1], got {coverage}")
    k = min(v.size - 1, max(1, int(coverage * v.size)))
    widths = v[k:] - v[:-k]
    i = int(np.argmin(widths))
    return float(v[i]), float(v[i + k])


def cuboid_dimensions_from_points(
    point_sets: Iterable[np.ndarray | torch.Tensor], coverage: float = 0.99
) -> tuple[Range, Range, Range]:
    """Per-axis shortest intervals holding ``coverage`` of all CAD vertices of a category.

    Args:
        point_sets: the vertices ``(N_i, 3)`` of each CAD model of the category (object frame).
        coverage: fraction of the pooled vertices each axis interval must hold.

    Returns:
        ``(x_range, y_range, z_range)``.
    """
    pts = [np.asarray(p, dtype=np.float64).reshape(-1, 3) for p in point_sets]
    if not pts or sum(len(p) for p in pts) < 2:
        raise ValueError("point_sets: no CAD vertices given")
    allp = np.concatenate(pts)
    if not np.isfinite(allp).all():
        raise ValueError("point_sets: CAD vertices contain NaN or inf")
    return tuple(shortest_interval(allp[:, a], coverage) for a in range(3))  # type: ignore[return-value]


def category_cuboid(
    category: str, n_vertices: int = 1000, ranges: tuple[Range, Range, Range] | None = None
) -> CuboidMesh:
    """The cuboid of a category: ``ranges`` if given, else :data:`CATEGORY_DIMENSIONS`."""
    if ranges is None:
        if category not in CATEGORY_DIMENSIONS:
            raise ValueError(f"category: unknown {category!r}; known: {sorted(CATEGORY_DIMENSIONS)} (or pass ranges=)")
        ranges = CATEGORY_DIMENSIONS[category]
    return make_cuboid(*ranges, n_vertices=n_vertices)


def vertex_visibility(
    mesh: CuboidMesh,
    poses: torch.Tensor,
    camera,
    backend: str = "auto",
) -> torch.Tensor:
    """Which vertices are visible in each pose.

    A vertex is visible when it projects inside the image and at least one face that holds it wins a
    pixel of the z-buffer at the camera's resolution (self-occlusion; NeuralVS's rule). For a convex
    mesh rendered at a resolution where each face covers pixels, this is exactly front-facing-ness.
    Use the image resolution (not a coarse feature grid) for reliable results.

    Args:
        mesh: the cuboid.
        poses: ``(B, 4)`` poses.
        camera: a :class:`nvsm.geometry.Camera`; its ``image_size`` is the z-buffer's resolution.
        backend: rasteriser backend (``"auto"``, ``"torch"``, ``"gl"``).

    Returns:
        ``(B, V)`` bool.
    """

    verts = mesh.vertices.to(poses.device, poses.dtype)
    faces = mesh.faces.to(poses.device)
    with torch.no_grad():
        uv, depth = project_points(verts, poses, camera)
        face_idx = get_rasterizer(backend, device=poses.device).face_index(uv, depth, faces, camera.image_size)
    b, f = poses.shape[0], faces.shape[0]
    won = torch.zeros(b * f + 1, dtype=torch.float32, device=poses.device)
    flat = face_idx.reshape(b, -1)
    key = torch.where(flat >= 0, flat + f * torch.arange(b, device=poses.device)[:, None], b * f)
    won[key.reshape(-1)] = 1.0
    won = won[:-1].reshape(b, f)
    count = torch.zeros(b, verts.shape[0], device=poses.device)
    for k in range(3):
        count.scatter_add_(1, faces[:, k].expand(b, -1), won)
    h, w = camera.image_size
    inside = (uv[..., 0] >= 0) & (uv[..., 0] < w) & (uv[..., 1] >= 0) & (uv[..., 1] < h)
    return (count > 0) & inside
