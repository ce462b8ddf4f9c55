import math

import numpy as np
import pytest
import torch
from PIL import Image
from scipy.spatial.transform import Rotation

from nvsm import geometry as G


def pascal_project_reference(X, a, e, theta, d, f, M, px, py):
    """Literal port of PASCAL3D+'s project_3d.m (independent of nvsm.geometry)."""
    X = np.asarray(X, dtype=np.float64)
    C = d * np.array([math.cos(e) * math.sin(a), -math.cos(e) * math.cos(a), math.sin(e)])
    a_, e_ = -a, -(math.pi / 2 - e)
    Rz = np.array([[math.cos(a_), -math.sin(a_), 0], [math.sin(a_), math.cos(a_), 0], [0, 0, 1]])
    Rx = np.array([[1, 0, 0], [0, math.cos(e_), -math.sin(e_)], [0, math.sin(e_), math.cos(e_)]])
    R = Rx @ Rz
    P = np.diag([M * f, M * f, -1.0]) @ np.concatenate([R, -R @ C[:, None]], axis=1)
    xh = P @ np.concatenate([X.T, np.ones((1, X.shape[0]))])
    x = xh[:2] / xh[2]
    R2 = np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])
    x = R2 @ x
    x[1] = -x[1]
    return (x + np.array([[px], [py]])).T


def test_projection_matches_pascal_formula():
    rng = np.random.default_rng(0)
    X = rng.uniform(-0.6, 0.6, (50, 3))
    for _ in range(20):
        a, e, t = rng.uniform(0, 2 * math.pi), rng.uniform(-0.5, 1.2), rng.uniform(-0.6, 0.6)
        d, f, M = rng.uniform(3, 12), 1.0, 3000.0
        px, py = rng.uniform(100, 500), rng.uniform(100, 400)
        ref = pascal_project_reference(X, a, e, t, d, f, M, px, py)
        poses = G.make_poses(a, e, t, d, dtype=torch.float64)
        cam = G.Camera(f * M, (600, 800), torch.tensor([px, py], dtype=torch.float64))
        uv, depth = G.project_points(torch.from_numpy(X), poses, cam)
        assert np.abs(uv[0].numpy() - ref).max() < 1e-6
        assert (depth > 0).all()


def test_projection_batched_camera_and_points():
    poses = G.make_poses([0.1, 1.0, 2.0], [0.2, 0.0, -0.1], [0.0, 0.1, 0.0], [5.0, 6.0, 7.0], dtype=torch.float64)
    pts = torch.randn(3, 10, 3, dtype=torch.float64) * 0.3
    cam = G.Camera(torch.tensor([3000.0, 2000.0, 1000.0]), (256, 672), torch.tensor([[336.0, 128.0]] * 3))
    uv, _ = G.project_points(pts, poses, cam)
    for b in range(3):
        one = G.Camera(float(cam.focal[b]), (256, 672))
        uv_b, _ = G.project_points(pts[b], poses[b : b + 1], one)
        assert torch.allclose(uv[b], uv_b[0], atol=1e-9)


def test_origin_projects_to_principal_point():
    poses = G.make_poses(torch.rand(8) * 6, torch.rand(8) - 0.3, torch.rand(8) - 0.5, 5.0, dtype=torch.float64)
    cam = G.Camera(3000.0, (256, 672))
    uv, depth = G.project_points(torch.zeros(1, 3, dtype=torch.float64), poses, cam)
    assert torch.allclose(uv[:, 0], torch.tensor([336.0, 128.0], dtype=torch.float64), atol=1e-9)
    assert torch.allclose(depth[:, 0], torch.full((8,), 5.0, dtype=torch.float64))


def test_azimuth_zero_sees_front_and_elevation_looks_down():
    # a point on the front (-y) is closer than one on the back; a point above the origin appears above it
    cam = G.Camera(3000.0, (256, 672))
    pts = torch.tensor([[0, -0.5, 0], [0, 0.5, 0], [0, 0, 0.3]], dtype=torch.float64)
    uv, depth = G.project_points(pts, G.make_poses(0.0, 0.0, 0.0, 5.0, dtype=torch.float64), cam)
    assert depth[0, 0] < depth[0, 1]
    assert uv[0, 2, 1] < 128  # rows grow downward
    # +x appears on the right at azimuth 0
    uvx, _ = G.project_points(
        torch.tensor([[0.3, 0, 0]], dtype=torch.float64), G.make_poses(0.0, dtype=torch.float64), cam
    )
    assert uvx[0, 0, 0] > 336
    # elevation > 0: the camera is above, so the top of the object is closer
    _, dz = G.project_points(
        torch.tensor([[0, 0, 0.3], [0, 0, -0.3]], dtype=torch.float64), G.make_poses(0.0, 0.5, dtype=torch.float64), cam
    )
    assert dz[0, 0] < dz[0, 1]


def test_camera_center_is_where_the_camera_is():
    poses = G.make_poses(
        torch.rand(5) * 6, torch.rand(5) - 0.5, torch.rand(5) - 0.5, 4.0 + torch.rand(5), dtype=torch.float64
    )
    c = G.camera_center(poses[:, 0], poses[:, 1], poses[:, 3])
    xc = G.transform_points(c[:, None, :].clone(), poses)
    assert xc.abs().max() < 1e-9
    ang = G.camera_center_to_angles(c)
    assert torch.allclose(ang[:, 0], poses[:, 0] % (2 * math.pi), atol=1e-9)
    assert torch.allclose(ang[:, 1:], poses[:, [1, 3]], atol=1e-9)


def test_rotation_angle_round_trip():
    g = torch.Generator().manual_seed(1)
    a = torch.rand(200, generator=g, dtype=torch.float64) * 2 * math.pi
    e = (torch.rand(200, generator=g, dtype=torch.float64) - 0.5) * 3.0
    t = (torch.rand(200, generator=g, dtype=torch.float64) - 0.5) * 6.2
    R = G.camera_rotation(a, e, t)
    assert torch.allclose(R @ R.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand(200, 3, 3), atol=1e-12)
    back = G.rotation_to_angles(R)
    assert torch.allclose(back[:, 0], a, atol=1e-9)
    assert torch.allclose(back[:, 1], e, atol=1e-9)
    assert torch.allclose(back[:, 2], t, atol=1e-9)
    # the pole: only the rotation matters
    Rp = G.camera_rotation(
        torch.tensor(1.0, dtype=torch.float64),
        torch.tensor(math.pi / 2, dtype=torch.float64),
        torch.tensor(0.3, dtype=torch.float64),
    )
    bp = G.rotation_to_angles(Rp)
    assert torch.allclose(G.camera_rotation(bp[0], bp[1], bp[2]), Rp, atol=1e-9)


def test_rotation_error_matches_scipy_and_arccos():
    rng = np.random.default_rng(2)
    r1 = Rotation.random(300, random_state=3).as_matrix()
    r2 = Rotation.random(300, random_state=4).as_matrix()
    ours = G.rotation_error(torch.from_numpy(r1), torch.from_numpy(r2)).numpy()
    ref = (Rotation.from_matrix(np.transpose(r1, (0, 2, 1)) @ r2)).magnitude()
    assert np.abs(ours - ref).max() < 1e-9
    tr = np.trace(np.transpose(r1, (0, 2, 1)) @ r2, axis1=1, axis2=2)
    assert np.abs(ours - np.arccos(np.clip((tr - 1) / 2, -1, 1))).max() < 1e-6
    # exact near 0 and pi, where arccos loses precision
    for ang in (1e-7, 1e-3, math.pi - 1e-6, math.pi):
        R = torch.from_numpy(Rotation.from_rotvec([0.3 * ang, 0.4 * ang, math.sqrt(0.75) * ang]).as_matrix())
        err = G.rotation_error(torch.eye(3, dtype=torch.float64), R)
        assert abs(err.item() - ang) < 1e-9 * max(1.0, ang) or (ang == math.pi and abs(err.item() - math.pi) < 1e-7)
    del rng


def test_pose_error_single_angle_offsets():
    base = G.make_poses(1.0, 0.3, 0.1, dtype=torch.float64)
    for col in (0, 2):
        other = base.clone()
        other[0, col] += 0.3
        assert abs(G.pose_error(base, other).item() - 0.3) < 1e-9
    assert G.pose_error(base, base).item() < 1e-7


def test_rotation_error_nan_is_half_pi_and_metrics():
    R = torch.eye(3).expand(2, 3, 3).clone()
    R[1, 0, 0] = float("nan")
    err = G.rotation_error(R, torch.eye(3).expand(2, 3, 3))
    assert err[0] == 0 and abs(err[1].item() - math.pi / 2) < 1e-6
    m = G.pose_metrics(np.radians([5, 15, 25, 40, 90]))
    assert m.n == 5 and m.acc_pi_6 == pytest.approx(0.6) and m.acc_pi_18 == pytest.approx(0.2)
    assert m.median_error_deg == pytest.approx(25.0)
    assert G.pose_metrics([]).n == 0


def test_flip_mirrors_projection_of_symmetric_points():
    rng = np.random.default_rng(5)
    X = torch.from_numpy(rng.uniform(-0.5, 0.5, (30, 3)))
    Xm = X.clone()
    Xm[:, 0] = -Xm[:, 0]
    W, H = 672.0, 256.0
    for _ in range(10):
        p = G.make_poses(
            rng.uniform(0, 6.28), rng.uniform(-0.3, 1.0), rng.uniform(-0.5, 0.5), rng.uniform(4, 7), dtype=torch.float64
        )
        pr = torch.tensor([rng.uniform(300, 370), rng.uniform(100, 150)], dtype=torch.float64)
        uv, _ = G.project_points(X, p, G.Camera(3000.0, (256, 672), pr))
        uvf, _ = G.project_points(Xm, G.flip_poses(p), G.Camera(3000.0, (256, 672), G.flip_principal(pr, W)))
        assert torch.allclose(uvf[0, :, 0], W - uv[0, :, 0], atol=1e-9)
        assert torch.allclose(uvf[0, :, 1], uv[0, :, 1], atol=1e-9)
    f = G.flip_poses(G.make_poses(0.5, 0.2, 0.3))
    assert f[0, 0].item() == pytest.approx(2 * math.pi - 0.5) and f[0, 2].item() == pytest.approx(-0.3)
    del H


def test_feature_cells():
    uv = torch.tensor([[0.0, 0.0], [7.99, 8.0], [671.9, 255.9], [-0.1, 3.0]])
    cells, inside = G.feature_cells(uv, 8, (32, 84))
    assert cells.tolist() == [[0, 0], [1, 0], [31, 83], [0, -1]]
    assert inside.tolist() == [True, True, True, False]
    cam = G.Camera(3000.0, (256, 672)).for_stride(8)
    assert cam.image_size == (32, 84) and float(cam.focal) == 375.0
    assert torch.allclose(cam.principal, torch.tensor([42.0, 16.0], dtype=torch.float64))


def test_normalise_crop_places_content_exactly():
    # one bright pixel; after normalisation its centroid must land where CropInfo says
    img = np.zeros((300, 400), dtype=np.uint8)
    r0, c0 = 140, 230
    img[r0, c0] = 255
    pil = Image.fromarray(img)
    principal = (217.3, 151.8)
    crop, info = G.normalise_crop(
        pil, principal, distance=12.5, focal=3000.0, out_size=(64, 96), bbox=(200, 120, 260, 170)
    )
    assert info.scale == pytest.approx(2.5)
    a = np.asarray(crop, dtype=np.float64)
    rows, cols = np.mgrid[0 : a.shape[0], 0 : a.shape[1]]
    cu = ((cols + 0.5) * a).sum() / a.sum()
    cv = ((rows + 0.5) * a).sum() / a.sum()
    want = info.to_crop(np.array([c0 + 0.5, r0 + 0.5]))
    assert abs(cu - want[0]) < 0.05 and abs(cv - want[1]) < 0.05
    assert np.allclose(info.to_crop(np.array(principal)), [48, 32])
    assert np.allclose(info.to_source(info.to_crop(np.array([1.0, 2.0]))), [1.0, 2.0])
    assert info.bbox[0] == pytest.approx((200 - 217.3) * 2.5 + 48)


def test_normalise_crop_downscale_and_padding():
    img = Image.fromarray(np.full((200, 200, 3), 200, dtype=np.uint8))
    crop, info = G.normalise_crop(img, (100.0, 100.0), distance=1.0, focal=3000.0, out_size=(100, 100))
    a = np.asarray(crop)
    assert info.scale == pytest.approx(0.2)
    assert a[50, 50].tolist() == [200, 200, 200]  # inside the (40 px wide) source
    assert a[2, 2].tolist() == [0, 0, 0]  # zero padding outside


def test_bad_inputs_raise_clear_errors():
    cam = G.Camera(3000.0, (256, 672))
    with pytest.raises(ValueError, match="poses"):
        G.project_points(torch.zeros(4, 3), torch.tensor([[float("nan"), 0.0, 0.0, 5.0]]), cam)
    with pytest.raises(ValueError, match="behind"):
        G.project_points(torch.tensor([[0.0, -1.0, 0.0]]), G.make_poses(0.0, 0.0, 0.0, 0.5), cam)
    with pytest.raises(ValueError, match="points"):
        G.project_points(torch.zeros(4, 2), G.make_poses(0.0), cam)
    with pytest.raises(ValueError, match="distance"):
        G.project_points(torch.zeros(4, 3), G.make_poses(0.0, 0.0, 0.0, -1.0), cam)
    with pytest.raises(ValueError, match="focal"):
        G.Camera(-1.0, (10, 10))
    with pytest.raises(ValueError, match="image_size"):
        G.Camera(1.0, (0, 10))
    with pytest.raises(ValueError, match="distance"):
        G.normalisation_scale(0.0, 3000.0)


# ------------------------------------------------------------------------------ gradients
# What training and the pose refinement differentiate (nvsm.pose refines (B, 4) poses by Adam through
# the projection; the vertex targets come from projected points): analytic gradients against finite
# differences, in double precision.


def _poses(*rows):
    return torch.tensor(rows, dtype=torch.float64, requires_grad=True)


def test_gradcheck_camera_rotation_and_centre():
    az, el, th = (
        torch.tensor(x, dtype=torch.float64, requires_grad=True) for x in ([0.3, 2.9], [0.2, -0.4], [0.1, 0.5])
    )
    assert torch.autograd.gradcheck(G.camera_rotation, (az, el, th))
    d = torch.tensor([5.0, 7.5], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(G.camera_center, (az, el, d))
    poses = _poses([0.3, 0.2, 0.1, 5.0], [4.0, 1.1, -0.7, 9.0])
    assert torch.autograd.gradcheck(G.pose_to_rotation, (poses,))
    assert torch.autograd.gradcheck(G.pose_to_extrinsics, (poses,))


def test_gradcheck_projection_in_points_and_poses():
    g = torch.Generator().manual_seed(0)
    points = (torch.rand(6, 3, generator=g, dtype=torch.float64) - 0.5).requires_grad_(True)
    poses = _poses([0.3, 0.2, 0.1, 5.0], [2.5, 0.9, -0.3, 4.0])
    cam = G.Camera(300.0, (64, 96), torch.tensor([48.0, 30.0], dtype=torch.float64))
    assert torch.autograd.gradcheck(G.transform_points, (points, poses))
    assert torch.autograd.gradcheck(lambda p, q: G.project_points(p, q, cam), (points, poses))
    # per-pose points (B, N, 3) and per-pose focal and principal point
    cam2 = G.Camera(
        torch.tensor([300.0, 200.0], dtype=torch.float64),
        (64, 96),
        torch.tensor([[48.0, 30.0], [40.0, 33.0]], dtype=torch.float64),
    )
    both = points.detach().expand(2, -1, -1).clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda p, q: G.project_points(p, q, cam2), (both, poses))


def test_gradcheck_rotation_error_away_from_zero():
    """The docstring's promise: a finite, correct gradient away from exactly 0 (the atan2 form), at a
    small error (1e-3 rad) and at ordinary ones."""
    pred = _poses([0.3, 0.2, 0.1, 5.0], [1.0, 0.4, -0.2, 5.0], [2.0, -0.1, 0.3, 5.0])
    gt = torch.tensor([[0.301, 0.2, 0.1, 5.0], [1.5, 0.1, 0.2, 5.0], [0.5, 0.3, -0.4, 5.0]], dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda p: G.rotation_error(G.pose_to_rotation(p), G.pose_to_rotation(gt)), (pred,))
    assert torch.autograd.gradcheck(lambda p: G.pose_error(p, gt), (pred,))
