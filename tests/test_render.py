import logging
import math
import os

import pytest
import torch

import nvsm.render as R
from nvsm.geometry import Camera, make_poses, project_points
from nvsm.mesh import category_cuboid, make_cuboid
from nvsm.render.base import barycentrics
from nvsm.render.raster_torch import TorchRasterizer

BACKENDS = ["torch", "gl"]


@pytest.fixture(autouse=True, scope="module")
def _require_gl_in_ci():
    # On CI the gl backend must really run: a silent fallback would make the gl tests meaningless.
    if os.environ.get("CI") and not R.gl_available():
        pytest.fail("the gl backend is unavailable on CI (moderngl/EGL)")


def random_poses(b, seed=0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    return make_poses(
        torch.rand(b, generator=g) * 2 * math.pi,
        torch.rand(b, generator=g) * 0.9 - 0.2,
        torch.rand(b, generator=g) * 0.4 - 0.2,
        4.5 + torch.rand(b, generator=g),
        dtype=dtype,
    )


def smooth_features(vertices, d=16, seed=0):
    g = torch.Generator().manual_seed(seed)
    w = torch.randn(3, d // 2, generator=g, dtype=vertices.dtype) * 2.0
    f = torch.cat([torch.sin(vertices @ w), torch.cos(vertices @ w)], 1)
    return f / f.norm(dim=1, keepdim=True)


def brute_force_face_index(uv, depth, faces, image_size):
    """Independent reference: every face against every pixel centre, exact perspective depth."""
    h, w = image_size
    b = uv.shape[0]
    out = torch.full((b, h, w), -1, dtype=torch.long)
    rows, cols = torch.meshgrid(torch.arange(h) + 0.5, torch.arange(w) + 0.5, indexing="ij")
    p = torch.stack([cols, rows], -1).reshape(-1, 2).double()
    for i in range(b):
        q = uv[i].double()[faces]  # F,3,2
        z = depth[i].double()[faces]
        best = torch.full((p.shape[0],), float("inf"), dtype=torch.float64)
        for f in range(faces.shape[0]):
            q0, q1, q2 = q[f]
            area = (q1[0] - q0[0]) * (q2[1] - q0[1]) - (q2[0] - q0[0]) * (q1[1] - q0[1])
            if abs(area) < 1e-12:
                continue
            l0 = ((q1[0] - p[:, 0]) * (q2[1] - p[:, 1]) - (q1[1] - p[:, 1]) * (q2[0] - p[:, 0])) / area
            l1 = ((q2[0] - p[:, 0]) * (q0[1] - p[:, 1]) - (q2[1] - p[:, 1]) * (q0[0] - p[:, 0])) / area
            l2 = 1 - l0 - l1
            inside = (l0 >= 0) & (l1 >= 0) & (l2 >= 0)
            zz = 1.0 / (l0 / z[f, 0] + l1 / z[f, 1] + l2 / z[f, 2])
            better = inside & (zz < best - 1e-12)
            best = torch.where(better, zz, best)
            out[i].view(-1)[better] = f
    return out


def test_torch_backend_matches_brute_force():
    m = make_cuboid((-0.4, 0.4), (-0.5, 0.5), (-0.3, 0.3), n_vertices=120)
    cam = Camera(160.0, (24, 32))
    poses = random_poses(3, seed=1, dtype=torch.float64)
    uv, depth = project_points(m.vertices.double(), poses, cam)
    ours = TorchRasterizer(max_candidates=500).face_index(uv, depth, m.faces, cam.image_size)  # many chunks
    ref = brute_force_face_index(uv, depth, m.faces, cam.image_size)
    assert ((ours >= 0) == (ref >= 0)).float().mean() > 0.995
    both = (ours >= 0) & (ref >= 0)
    # a differing face must be an adjacent one (a shared edge through the pixel centre)
    assert (ours[both] == ref[both]).float().mean() > 0.99


def test_backends_agree():
    if not R.gl_available():
        pytest.skip("gl backend unavailable")
    m = category_cuboid("car")
    feats = torch.randn(m.n_vertices, 128)
    for size in [(32, 32), (32, 84), (64, 64)]:
        cam = Camera(3.75 * size[1], size)
        poses = random_poses(48, seed=size[1])
        a = R.render_features(m.vertices, m.faces, feats, poses, cam, backend="torch")
        b = R.render_features(m.vertices, m.faces, feats, poses, cam, backend="gl")
        assert (a.mask != b.mask).float().mean() <= 0.005
        assert (a.face_idx != b.face_idx).float().mean() <= 0.01
        same = a.face_idx == b.face_idx
        assert (a.features - b.features).abs()[same].max() <= 1e-4
        assert a.mask.float().mean() > 0.1  # the object is really in view


def test_interpolated_positions_lie_on_pixel_rays():
    """Render the vertices' own 3D positions: with perspective-correct barycentrics each pixel must
    show the 3D surface point its ray hits, i.e. re-projecting it lands on the pixel centre."""
    m = make_cuboid((-0.4, 0.4), (-0.5, 0.5), (-0.3, 0.3), n_vertices=300)
    cam = Camera(200.0, (40, 48))
    poses = random_poses(4, seed=3, dtype=torch.float64)
    for backend in BACKENDS:
        out = R.render_features(m.vertices.double(), m.faces, m.vertices.double(), poses, cam, backend=backend)
        for i in range(4):
            pts = out.features[i][out.mask[i]]  # (P, 3) surface points
            uv, depth = project_points(pts, poses[i : i + 1], cam)
            rows, cols = torch.nonzero(out.mask[i], as_tuple=True)
            centre = torch.stack([cols, rows], -1).double() + 0.5
            assert (uv[0] - centre).abs().max() < 1e-6
            frag_depth = out.fragments.dense_depth()[i][out.mask[i]]
            assert (depth[0] - frag_depth).abs().max() < 1e-6
        # screen-space interpolation is not exact under perspective
        flat = R.render_features(
            m.vertices.double(), m.faces, m.vertices.double(), poses, cam, backend=backend, perspective_correct=False
        )
        uv, _ = project_points(flat.features[0][flat.mask[0]], poses[:1], cam)
        rows, cols = torch.nonzero(flat.mask[0], as_tuple=True)
        assert (uv[0] - (torch.stack([cols, rows], -1).double() + 0.5)).abs().max() > 1e-4


@pytest.mark.parametrize("backend", BACKENDS)
def test_gradcheck(backend):
    m = make_cuboid((-0.4, 0.4), (-0.5, 0.5), (-0.3, 0.3), n_vertices=40)
    cam = Camera(60.0, (12, 14))
    poses = make_poses([0.7, 2.3], [0.3, 0.1], [0.1, -0.2], [5.0, 5.5], dtype=torch.float64).requires_grad_(True)
    feats = torch.randn(m.n_vertices, 3, dtype=torch.float64, requires_grad=True)
    verts = m.vertices.double()

    def fn(p, f):
        return R.render_features(verts, m.faces, f, p, cam, backend=backend).features

    assert torch.autograd.gradcheck(fn, (poses, feats), eps=1e-6, atol=1e-5, rtol=1e-3)


@pytest.mark.parametrize("backend", BACKENDS)
def test_recovers_azimuth_offset_by_gradient_descent(backend):
    m = category_cuboid("car")
    cam = Camera(3000.0 / 8, (32, 84))  # the car's stride-8 feature grid
    feats = smooth_features(m.vertices)
    gt = make_poses(1.0, 0.2, 0.05, 5.0)
    target = R.render_features(m.vertices, m.faces, feats, gt, cam, backend=backend).features
    az = torch.tensor(1.0 + math.radians(20.0), requires_grad=True)
    opt = torch.optim.Adam([az], lr=0.02)
    for _ in range(150):
        p = torch.stack([az, gt[0, 1], gt[0, 2], gt[0, 3]])[None]
        out = R.render_features(m.vertices, m.faces, feats, p, cam, backend=backend).features
        loss = ((out - target) ** 2).sum(-1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert abs(math.degrees(az.item() - 1.0)) < 1.0


def test_per_image_features_and_renderer_module():
    m = make_cuboid((-0.4, 0.4), (-0.5, 0.5), (-0.3, 0.3), n_vertices=200)
    cam = Camera(150.0, (24, 24))
    poses = random_poses(2)
    f = torch.randn(m.n_vertices, 5)
    shared = R.render_features(m.vertices, m.faces, f, poses, cam, backend="torch").features
    per = R.render_features(m.vertices, m.faces, f.expand(2, -1, -1), poses, cam, backend="torch").features
    assert torch.allclose(shared, per)
    mod = R.FeatureRenderer(m.vertices, m.faces, backend="torch")
    assert torch.allclose(mod(f, poses, cam).features, shared)
    assert shared.shape == (2, 24, 24, 5)
    assert (shared[~R.render_features(m.vertices, m.faces, f, poses, cam, backend="torch").mask] == 0).all()


@pytest.mark.parametrize("backend", BACKENDS)
def test_bad_inputs(backend):
    m = make_cuboid((-0.5, 0.5), (-0.5, 0.5), (-0.5, 0.5), n_vertices=100)
    cam = Camera(100.0, (16, 16))
    f = torch.randn(m.n_vertices, 4)
    good = make_poses(0.3, 0.2, 0.0, 5.0)
    with pytest.raises(ValueError, match="faces"):
        R.render_features(m.vertices, m.faces[:0], f, good, cam, backend=backend)
    with pytest.raises(ValueError, match="poses"):
        R.render_features(m.vertices, m.faces, f, make_poses(float("nan"), 0.0), cam, backend=backend)
    with pytest.raises(ValueError, match="behind"):
        R.render_features(
            m.vertices, m.faces, f, make_poses(0.0, 0.0, 0.0, 0.3), cam, backend=backend
        )  # camera inside the cube
    with pytest.raises(ValueError, match="features"):
        R.render_features(m.vertices, m.faces, f[:-1], good, cam, backend=backend)
    with pytest.raises(ValueError, match="backend"):
        R.get_rasterizer("vulkan")


def test_gl_unavailable_falls_back_once(monkeypatch, caplog):
    import nvsm.render.raster_gl as rgl

    class Broken:
        def __init__(self):
            raise rgl.GLUnavailable("no EGL display (simulated)")

    monkeypatch.setattr(rgl, "GLRasterizer", Broken)
    monkeypatch.setattr(R, "_GL_INSTANCE", None)
    monkeypatch.setattr(R, "_GL_FAILED", None)
    with caplog.at_level(logging.WARNING, logger="nvsm.render"):
        r1 = R.get_rasterizer("gl")
        r2 = R.get_rasterizer("auto")
    assert r1.name == "torch" and r2.name == "torch"
    warnings = [r for r in caplog.records if "unavailable" in r.getMessage()]
    assert len(warnings) == 1 and "simulated" in warnings[0].getMessage()


def test_barycentrics_sum_to_one_and_reproduce_pixel():
    m = make_cuboid((-0.4, 0.4), (-0.5, 0.5), (-0.3, 0.3), n_vertices=200)
    cam = Camera(150.0, (24, 24))
    poses = random_poses(2, dtype=torch.float64)
    uv, depth = project_points(m.vertices.double(), poses, cam)
    fi = TorchRasterizer().face_index(uv, depth, m.faces, cam.image_size)
    fr = barycentrics(uv, depth, m.faces, fi, perspective_correct=False)
    assert torch.allclose(fr.bary.sum(-1), torch.ones_like(fr.bary[:, 0]))
    assert (fr.bary > -1e-9).all()
    bi = fr.pix // (24 * 24)
    q = uv[bi[:, None], m.faces[fr.pix_face]]
    p = (fr.bary[..., None] * q).sum(1)
    rem = fr.pix % (24 * 24)
    centre = torch.stack([rem % 24, rem // 24], -1).double() + 0.5
    assert torch.allclose(p, centre, atol=1e-9)


def test_gl_backend_is_unaffected_by_other_gl_contexts():
    """Another moderngl context made current after ours (e.g. the data renderer) must not receive
    the rasteriser's calls (it did: wrong face ids, found by a test-order-dependent failure)."""
    if not R.gl_available():
        pytest.skip("gl backend unavailable")
    import moderngl

    m = category_cuboid("car")
    cam = Camera(120.0, (32, 84))
    poses = random_poses(6, seed=9)
    uv, depth = project_points(m.vertices, poses, cam)
    gl = R.get_rasterizer("gl")
    before = gl.face_index(uv, depth, m.faces, cam.image_size)
    other = moderngl.create_standalone_context(backend="egl")  # becomes current
    fbo = other.simple_framebuffer((16, 16))
    fbo.use()
    after = gl.face_index(uv, depth, m.faces, cam.image_size)
    other.release()
    released = gl.face_index(uv, depth, m.faces, cam.image_size)
    assert torch.equal(before, after) and torch.equal(before, released)
    ref = TorchRasterizer().face_index(uv, depth, m.faces, cam.image_size)
    assert (after == ref).float().mean() > 0.99
