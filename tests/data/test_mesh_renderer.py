"""Rendering textured meshes for ``nvsm data synth`` (nvsm.data.mesh_renderer): the OpenGL matrix
reproduces PASCAL3D+'s projection (worked through clip space by hand), and, where moderngl runs
(EGL), a flat square renders its texture colour inside the outline that :mod:`nvsm.geometry`
projects and nothing outside it."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from nvsm.data.asset_types import AssetSpec, TexturedMesh
from nvsm.data.mesh_renderer import gl_projection
from nvsm.geometry import Camera, make_poses, project_points
from nvsm.render import gl_available


def test_gl_projection_gives_pascal3ds_pixels_and_depth_range():
    f, w, h, px, py, near, far = 400.0, 64, 48, 30.0, 20.0, 0.1, 100.0
    proj = gl_projection(f, w, h, px, py, near, far)
    for x, y, z in [(0.5, 0.25, -5.0), (-1.0, 0.4, -2.0), (0.0, 0.0, -50.0)]:
        clip = proj @ [x, y, z, 1.0]
        ndc = clip[:3] / clip[3]
        u = (ndc[0] + 1) / 2 * w  # OpenGL's window x
        row = h - (ndc[1] + 1) / 2 * h  # OpenGL's window y counts up from the bottom; rows count down
        assert u == pytest.approx(px + f * x / -z) and row == pytest.approx(py - f * y / -z)
    for z, depth in ((-near, -1.0), (-far, 1.0)):
        clip = proj @ [0.0, 0.0, z, 1.0]
        assert clip[2] / clip[3] == pytest.approx(depth)


def test_a_flat_square_renders_its_colour_inside_its_projected_outline():
    if not gl_available():  # asked here, not at collection: the context is made only when this runs
        pytest.skip("no OpenGL (EGL) context here")
    from nvsm.data.mesh_renderer import MeshRenderer

    # a square in the object's x-z plane (facing -y: azimuth 0 looks at it), half a unit each way
    vertices = np.array([[-0.5, 0, -0.5], [0.5, 0, -0.5], [0.5, 0, 0.5], [-0.5, 0, 0.5]], np.float32)
    faces = np.array([[0, 1, 2], [0, 2, 3]], np.int64)
    uv = np.full((4, 2), 0.5, np.float32)
    texture = Image.new("RGBA", (4, 4), (200, 100, 50, 255))
    spec = AssetSpec("car", "test/square", "test", Path("square"), "CC0")
    mesh = TexturedMesh(vertices, faces, uv, texture, spec, 1.0, np.zeros(3, np.float32))
    h, w, focal = 48, 64, 150.0
    pose = (0.0, 0.0, 0.0, 5.0)
    rgba = MeshRenderer((h, w), supersample=2).render(mesh, pose, focal, (w / 2, h / 2), ambient=1.0)
    assert rgba.shape == (h, w, 4) and rgba.dtype == np.uint8
    uv_px, _ = project_points(torch.from_numpy(vertices), make_poses(*pose), Camera(focal, (h, w)))
    (u0, v0), (u1, v1) = uv_px[0].min(0).values.tolist(), uv_px[0].max(0).values.tolist()
    assert (u0, u1) == pytest.approx((w / 2 - 15, w / 2 + 15)) and (v0, v1) == pytest.approx((h / 2 - 15, h / 2 + 15))
    inside = rgba[math.ceil(v0) + 1 : math.floor(v1) - 1, math.ceil(u0) + 1 : math.floor(u1) - 1]
    assert (inside == (200, 100, 50, 255)).all()  # full light (ambient 1): the texture itself
    outside = np.ones((h, w), bool)
    outside[math.floor(v0) : math.ceil(v1), math.floor(u0) : math.ceil(u1)] = False
    assert (rgba[outside] == 0).all()  # transparent black around it (premultiplied)
