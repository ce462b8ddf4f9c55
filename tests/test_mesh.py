import numpy as np
import pytest
import torch

from nvsm import mesh as M
from nvsm.geometry import Camera, make_poses


def test_unit_cube_counts_match_nemo():
    m = M.make_cuboid((-0.5, 0.5), (-0.5, 0.5), (-0.5, 0.5), n_vertices=1000)
    assert m.n_vertices == 1014 and m.n_faces == 1728  # 13 samples per axis, as NeMo's meshelize
    box = M.make_cuboid((-0.2, 0.2), (-0.45, 0.45), (-0.15, 0.15))
    assert box.n_vertices == 1088
    assert M.make_cuboid((0, 1), (0, 1), (0, 1), n_vertices=300).n_vertices < 400


def test_vertices_on_surface_and_faces_outward():
    m = M.make_cuboid((-0.3, 0.5), (-0.6, 0.4), (-0.1, 0.2))
    v = m.vertices.double()
    lo = torch.tensor([-0.3, -0.6, -0.1], dtype=torch.float64)
    hi = torch.tensor([0.5, 0.4, 0.2], dtype=torch.float64)
    on = ((v - lo).abs() < 1e-6) | ((v - hi).abs() < 1e-6)
    assert on.any(1).all()
    assert ((v >= lo - 1e-6) & (v <= hi + 1e-6)).all()
    tri = v[m.faces]
    normal = torch.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0], dim=1)
    centroid = tri.mean(1) - (lo + hi) / 2
    assert ((normal * centroid).sum(1) > 0).all()
    # six sheets, each vertex tagged with its sheet
    assert sorted(m.sheet.unique().tolist()) == [0, 1, 2, 3, 4, 5]
    assert ((v[m.sheet == 2][:, 1] - lo[1]).abs() < 1e-6).all()


def test_shortest_interval_and_cad_dimensions():
    rng = np.random.default_rng(0)
    core = rng.uniform(-1, 1, 9900)
    outliers = np.full(50, 50.0)  # 0.5% far away
    lo, hi = M.shortest_interval(np.concatenate([core, outliers]), 0.99)
    assert -1.01 < lo < -0.95 and 0.95 < hi < 1.01
    pts = [rng.uniform([-0.2, -0.5, -0.1], [0.2, 0.5, 0.1], (500, 3)) for _ in range(3)]
    pts.append(np.array([[0, 10.0, 0]] * 10))
    dims = M.cuboid_dimensions_from_points(pts)
    assert dims[1][1] < 0.6  # the far outliers are excluded
    m = M.category_cuboid("car", ranges=dims)
    assert m.ranges == tuple(tuple(r) for r in dims)


def test_mesh_round_trip_and_errors():
    m = M.category_cuboid("car")
    m2 = M.CuboidMesh.from_dict(m.to_dict())
    assert torch.equal(m.vertices, m2.vertices) and torch.equal(m.faces, m2.faces)
    with pytest.raises(ValueError, match="category"):
        M.category_cuboid("spaceship")
    with pytest.raises(ValueError, match="y_range"):
        M.make_cuboid((0, 1), (1, 0), (0, 1))
    with pytest.raises(ValueError, match="point_sets"):
        M.cuboid_dimensions_from_points([])


@pytest.mark.parametrize("backend", ["torch", "gl"])
def test_visibility_is_front_facing_sheets(backend):
    m = M.make_cuboid((-0.5, 0.5), (-0.5, 0.5), (-0.5, 0.5), n_vertices=600)
    cam = Camera(400.0, (128, 128))  # the cube spans about 90 px
    # azimuth 0, elevation 0: the camera sits on -y and sees only the -y sheet (sheet 2)
    vis = M.vertex_visibility(m, make_poses(0.0, 0.0, 0.0, 5.0), cam, backend=backend)
    assert torch.equal(vis[0], m.sheet == 2)
    # from above-front: the -y and +z sheets
    vis = M.vertex_visibility(m, make_poses(0.0, 0.5, 0.0, 5.0), cam, backend=backend)
    assert torch.equal(vis[0], (m.sheet == 2) | (m.sheet == 5))
    # azimuth 90 deg puts the camera on +x
    vis = M.vertex_visibility(m, make_poses(torch.pi / 2, 0.0, 0.0, 5.0), cam, backend=backend)
    assert torch.equal(vis[0], m.sheet == 1)


def test_visibility_outside_image():
    m = M.make_cuboid((-0.5, 0.5), (-0.5, 0.5), (-0.5, 0.5), n_vertices=600)
    cam = Camera(800.0, (128, 128), principal=(10.0, 64.0))  # object half out of the left edge
    vis = M.vertex_visibility(m, make_poses(0.0, 0.0, 0.0, 5.0), cam, backend="torch")
    front = m.sheet == 2
    assert vis[0][front].any() and not vis[0][front].all()
    assert not vis[0][~front].any()
