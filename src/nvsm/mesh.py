"""The neural mesh: a closed box of six gridded faces whose vertices carry features, or that box
moved onto a category's mean shape.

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

**The car-shaped mesh** (``kind="car"``, not in the paper): the same grid, each vertex ``p`` moved
along the ray from the box centre ``c`` through it, ``p' = c + s_p (p - c)``, onto the mean outer
surface of the category's training models (:func:`radial_mean_surface`). Its faces, vertex count,
sheets and winding are the cuboid's; duplicated edge vertices move alike (same ray), so the mesh stays
closed. Unlike the cuboid it is not the same both ways round: a car's front and back differ in
silhouette (bonnet against boot, windscreen against rear window).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace

import numpy as np
import torch

from nvsm.configs.model import MESH_KINDS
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
    """The neural mesh: the gridded cuboid, or the cuboid moved radially (``kind="car"``).

    Attributes:
        vertices: ``(V, 3)`` float32 positions in the object frame.
        faces: ``(F, 3)`` int64 vertex indices, counter-clockwise seen from outside.
        ranges: the box ``((x0, x1), (y0, y1), (z0, z1))`` (the car-shaped mesh lies inside it).
        sheet: ``(V,)`` int64, which of the six cuboid faces (0..5: -x, +x, -y, +y, -z, +z) each
            vertex lies on (before any radial move).
        n_target: the target vertex count it was built with.
        kind: one of :data:`MESH_KINDS`.
        radial: ``(V,)`` float32 radial scales ``s_p`` of the car-shaped mesh (``None`` for the cuboid).
    """

    vertices: torch.Tensor
    faces: torch.Tensor
    ranges: tuple[Range, Range, Range]
    sheet: torch.Tensor
    n_target: int = 1000
    kind: str = "cuboid"
    radial: torch.Tensor | None = None

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])

    def to(self, device: torch.device | str) -> CuboidMesh:
        return replace(
            self,
            vertices=self.vertices.to(device),
            faces=self.faces.to(device),
            sheet=self.sheet.to(device),
            radial=None if self.radial is None else self.radial.to(device),
        )

    def to_dict(self) -> dict:
        """A JSON-friendly description from which :meth:`from_dict` rebuilds the same mesh."""
        d: dict = {"ranges": [list(r) for r in self.ranges], "n_target": self.n_target, "kind": self.kind}
        if self.radial is not None:
            d["radial"] = [float(x) for x in self.radial.tolist()]
        return d

    @staticmethod
    def from_dict(d: dict) -> CuboidMesh:
        return build_mesh([tuple(r) for r in d["ranges"]], int(d["n_target"]), d.get("kind", "cuboid"), d.get("radial"))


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


def build_mesh(
    ranges: Sequence[Sequence[float]],
    n_vertices: int = 1000,
    kind: str = "cuboid",
    radial: Sequence[float] | np.ndarray | torch.Tensor | None = None,
) -> CuboidMesh:
    """The neural mesh of a :class:`CuboidMesh` description: the cuboid ``ranges`` with about
    ``n_vertices`` vertices, moved by the radial scales ``radial (V,)`` when ``kind="car"``.

    Raises:
        ValueError: unknown ``kind``; ``radial`` missing for ``"car"``, given for ``"cuboid"``, or not
            one positive finite scale per vertex.
    """
    if kind not in MESH_KINDS:
        raise ValueError(f"mesh: one of {MESH_KINDS}, got {kind!r}")
    mesh = make_cuboid(*ranges, n_vertices=n_vertices)
    if kind == "cuboid":
        if radial is not None:
            raise ValueError("radial: only the car-shaped mesh has radial scales")
        return mesh
    if radial is None:
        raise ValueError("radial: the car-shaped mesh needs its radial scales (radial_mean_surface)")
    return deform_radially(mesh, radial, kind)


def box_centre(ranges: Sequence[Sequence[float]]) -> np.ndarray:
    """``(3,)`` float64 centre of the box ``((x0, x1), (y0, y1), (z0, z1))``."""
    return np.array([(float(lo) + float(hi)) / 2.0 for lo, hi in ranges])


def deform_radially(
    mesh: CuboidMesh, radial: Sequence[float] | np.ndarray | torch.Tensor, kind: str = "car"
) -> CuboidMesh:
    """``mesh`` with every vertex ``p`` moved to ``c + s_p (p - c)`` (``c``: the box centre, ``s_p``:
    ``radial (V,)``, positive); faces, sheets and ranges unchanged."""
    s = torch.as_tensor(np.asarray(radial, dtype=np.float32).reshape(-1))
    if s.shape[0] != mesh.n_vertices or not bool(torch.isfinite(s).all()) or not bool((s > 0).all()):
        raise ValueError(
            f"radial: need {mesh.n_vertices} positive finite scales (one per vertex), got {s.shape[0]} values"
        )
    c = torch.from_numpy(box_centre(mesh.ranges)).float()
    verts = c + s[:, None] * (mesh.vertices - c)
    return replace(mesh, vertices=verts.float(), kind=kind, radial=s.clone())


def sample_surface(vertices: np.ndarray, faces: np.ndarray, n: int, seed: int) -> np.ndarray:
    """``(n, 3)`` points drawn uniformly by area on the triangles ``faces`` of ``vertices`` (seeded)."""
    v = np.asarray(vertices, dtype=np.float64)
    tri = v[np.asarray(faces, dtype=np.int64)]  # (F, 3, 3)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    if not area.sum() > 0:
        raise ValueError("faces: the model has no area")
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(tri), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    flip = r1 + r2 > 1
    r1, r2 = np.where(flip, 1 - r1, r1), np.where(flip, 1 - r2, r2)
    t = tri[pick]
    return t[:, 0] + r1[:, None] * (t[:, 1] - t[:, 0]) + r2[:, None] * (t[:, 2] - t[:, 0])


def _outer_radius(dirs: np.ndarray, points: np.ndarray, centre: np.ndarray, cone_deg: float) -> np.ndarray:
    """``(V,)`` the largest distance from ``centre`` of the ``points`` within ``cone_deg`` of each unit
    direction ``dirs (V, 3)`` (the cone doubles until it holds a point)."""
    rel = points - centre
    rad = np.linalg.norm(rel, axis=1)
    u = rel / np.maximum(rad, 1e-12)[:, None]
    out = np.zeros(len(dirs))
    todo = np.arange(len(dirs))
    cone = cone_deg
    while todo.size and cone <= 180.0:
        cos = np.cos(np.radians(cone))
        for lo in range(0, todo.size, 256):
            idx = todo[lo : lo + 256]
            hit = (dirs[idx] @ u.T) >= cos  # (k, N)
            out[idx] = np.where(hit, rad[None, :], 0.0).max(1)
        todo = todo[out[todo] <= 0]
        cone *= 2
    return out


def radial_mean_surface(
    mesh: CuboidMesh,
    shapes: Sequence[tuple[np.ndarray, np.ndarray]],
    points_per_model: int = 20000,
    cone_deg: float = 6.0,
    smooth: int = 2,
    seed: int = 0,
) -> np.ndarray:
    """Radial scales that move the cuboid's vertices onto the models' mean outer surface.

    For each vertex ``p`` (ray ``d`` from the box centre ``c``) and each model, the model's outer
    radius along ``d`` is the largest distance from ``c`` of its surface samples (``points_per_model``,
    area-uniform, seeded by ``seed`` and the model's index) within ``cone_deg`` of ``d``; the radii are
    averaged over the models, smoothed ``smooth`` times over the grid's neighbours (duplicated edge
    vertices as one) and divided by ``|p - c|``, at most 1 (the mesh stays inside the box).

    Args:
        mesh: the category's cuboid.
        shapes: ``(vertices (N, 3), faces (F, 3))`` of each training model in the object frame.

    Returns:
        ``(V,)`` float32 scales in ``(0, 1]`` (deterministic for the same inputs).
    """
    if not shapes:
        raise ValueError("shapes: no models to take the mean surface of")
    c = box_centre(mesh.ranges)
    rel = mesh.vertices.double().numpy() - c
    norm = np.linalg.norm(rel, axis=1)
    dirs = rel / norm[:, None]
    radii = np.mean(
        [
            _outer_radius(dirs, sample_surface(v, f, points_per_model, seed + i), c, cone_deg)
            for i, (v, f) in enumerate(shapes)
        ],
        axis=0,
    )
    key = np.round(mesh.vertices.double().numpy(), 6)
    _, inv = np.unique(key, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    n_u = int(inv.max()) + 1
    r_u = np.bincount(inv, radii, n_u) / np.bincount(inv, None, n_u)
    f = inv[mesh.faces.numpy()]
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    edges = np.unique(np.sort(edges, axis=1), axis=0)
    deg = np.bincount(edges.reshape(-1), None, n_u)
    for _ in range(smooth):
        nb = np.bincount(edges[:, 0], r_u[edges[:, 1]], n_u) + np.bincount(edges[:, 1], r_u[edges[:, 0]], n_u)
        r_u = 0.5 * r_u + 0.5 * nb / np.maximum(deg, 1)
    scale = np.clip(r_u[inv] / norm, 1e-3, 1.0)
    return scale.astype(np.float32)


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
    mesh rendered at a resolution where each face covers pixels, this is exactly front-facing-ness;
    the rule needs no convexity (the car-shaped mesh's hidden hollows are hidden).
    Use the image resolution (not a coarse feature grid) for reliable results.

    Args:
        mesh: the neural mesh (cuboid or car-shaped: any closed mesh).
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
