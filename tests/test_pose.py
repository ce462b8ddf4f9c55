import math

import torch
import torch.nn.functional as F

from nvsm.geometry import Camera, make_poses, pose_error
from nvsm.mesh import category_cuboid
from nvsm.pose import PoseConfig, PoseEstimator
from nvsm.render import render_features


def synthetic_feature_maps(mesh, mem, poses, cam, noise=0.3, seed=0):
    """Feature maps of a known pose: the cuboid's own features rendered, plus noise; random clutter."""
    g = torch.Generator().manual_seed(seed)
    out = render_features(mesh.vertices, mesh.faces, mem, poses, cam, backend="torch")
    h, w = cam.image_size
    rnd = F.normalize(torch.randn(poses.shape[0], h, w, mem.shape[1], generator=g), dim=-1)
    fm = torch.where(out.mask[..., None], F.normalize(out.features + noise * rnd, dim=-1), rnd)
    return fm.permute(0, 3, 1, 2).contiguous()


def smooth_memory(mesh, d=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    w = torch.randn(3, d // 2, generator=g) * 4
    return F.normalize(torch.cat([torch.sin(mesh.vertices @ w), torch.cos(mesh.vertices @ w)], 1), dim=1)


def test_recovers_known_poses_from_rendered_features():
    mesh = category_cuboid("car")
    cam = Camera.canonical((128, 336), 0.5).for_stride(8)
    mem = smooth_memory(mesh)
    g = torch.Generator().manual_seed(1)
    b = 6
    gt = make_poses(
        torch.rand(b, generator=g) * 2 * math.pi,
        torch.rand(b, generator=g) * 0.6 - 0.1,
        torch.randn(b, generator=g) * 0.08,
        4.7 + 0.6 * torch.rand(b, generator=g),
    )
    fm = synthetic_feature_maps(mesh, mem, gt, cam)
    est = PoseEstimator(
        mesh.vertices, mesh.faces, mem, F.normalize(torch.randn(32), dim=0), cam, PoseConfig(steps=30, backend="torch")
    )
    res = est(fm)
    err = pose_error(res.poses, gt)
    assert math.degrees(err.max()) < 3.0, [math.degrees(e) for e in err]
    assert (pose_error(res.init, gt) < math.radians(35)).all()  # the grid found the right basin
    assert not res.failed.any() and (res.confidence > 0.3).all()
    # the true pose scores better than a pose turned by 180 degrees
    flipped = gt.clone()
    flipped[:, 0] += math.pi
    _, l_true, _ = est.refine(fm, gt, steps=0)
    _, l_flip, _ = est.refine(fm, flipped, steps=0)
    assert (l_true < l_flip).all()


def test_grid_is_nemos_144_poses_and_nan_inputs_do_not_crash():
    cfg = PoseConfig()
    assert cfg.initial_poses().shape == (144, 4)
    assert PoseConfig.nemo().steps == 300
    mesh = category_cuboid("car", n_vertices=300)
    cam = Camera.canonical((64, 168), 0.25).for_stride(8)
    mem = smooth_memory(mesh, 16)
    fm = F.normalize(torch.randn(2, 16, 8, 21), dim=1)
    fm[1] = float("nan")
    res = PoseEstimator(mesh.vertices, mesh.faces, mem, None, cam, PoseConfig(steps=3, backend="torch"))(fm)
    assert torch.isfinite(res.poses).all()
    assert res.failed.tolist() == [False, True]


def test_recovers_the_pose_of_a_rendered_image():
    """The whole image pipeline on a rendered photo: ImageNet features of a rendered car, vertex
    features sampled from that image at its known pose; render-and-compare from the 144-pose grid
    must find that pose again (a consistency check of projection, visibility, sampling, rendering
    and the pose search: any convention mismatch between them breaks it)."""
    import numpy as np

    from nvsm.backbones import build_backbone
    from nvsm.data.procedural import procedural_instances
    from nvsm.data.synth import MeshRenderer, composite
    from nvsm.geometry import project_points
    from nvsm.memory import VertexMemory, sample_features
    from nvsm.mesh import cuboid_dimensions_from_points, make_cuboid, vertex_visibility

    car = procedural_instances("car", n=1, seed=0)[0]
    h, w = 128, 336
    cam = Camera.canonical((h, w), 0.5)
    rgba = MeshRenderer((h, w)).render(car, (math.radians(60), math.radians(20), 0.05, 5.0), cam.focal, (w / 2, h / 2))
    img = torch.from_numpy(composite(rgba, np.full((h, w, 3), 120, np.uint8))).permute(2, 0, 1).float()[None] / 255
    gt = make_poses(math.radians(60), math.radians(20), 0.05, 5.0)
    net = build_backbone("effnet-lite0").eval()
    with torch.no_grad():
        fm = net(img)
    cub = make_cuboid(*cuboid_dimensions_from_points([car.vertices]))
    uv, _ = project_points(cub.vertices, gt, cam)
    mem = VertexMemory(cub.n_vertices, net.dim)
    mem.set_mean(sample_features(fm, uv, 8), vertex_visibility(cub, gt, cam))
    res = PoseEstimator(cub.vertices, cub.faces, mem.features, None, cam.for_stride(8), PoseConfig(steps=30))(fm)
    assert math.degrees(pose_error(res.init, gt).item()) < 35  # the grid pose nearest the truth wins
    assert math.degrees(pose_error(res.poses, gt).item()) < 3.0


def test_object_score_ranks_the_grid_by_mean_cosine_over_covered_cells():
    """init_score="object": each grid pose's loss is 1 - the mean cosine over the cells it covers
    (rendered features normalised per cell), checked against a direct computation from rendered
    maps; a map rendered at a grid pose scores 0 there, the lowest; "auto" picks it for ImageNet
    features only; an unknown choice is refused."""
    import pytest

    mesh = category_cuboid("car")
    cam = Camera.canonical((128, 336), 0.5).for_stride(8)
    mem = smooth_memory(mesh)
    cfg = PoseConfig(
        azimuths=6, elevations_deg=(0.0, 30.0), thetas_deg=(0.0,), steps=0, backend="torch", init_score="object"
    )
    est = PoseEstimator(mesh.vertices, mesh.faces, mem, None, cam, cfg)
    grid = est.init_poses
    fm = synthetic_feature_maps(mesh, mem, grid[[3, 7]], cam, noise=0.0)
    loss = est.score_grid(fm)
    assert loss.argmin(1).tolist() == [3, 7] and loss[0, 3].abs() < 1e-4 and loss[1, 7].abs() < 1e-4
    ren = render_features(mesh.vertices, mesh.faces, mem, grid, cam, backend="torch")
    r = F.normalize(ren.features, dim=-1)
    f = fm.permute(0, 2, 3, 1)
    direct = torch.stack([1 - ((r * f[i]).sum(-1) * ren.mask).sum((1, 2)) / ren.mask.sum((1, 2)) for i in range(2)])
    assert torch.allclose(loss, direct, atol=1e-4)
    assert not PoseEstimator(mesh.vertices, mesh.faces, mem, None, cam, PoseConfig(backend="torch")).object_score
    assert PoseEstimator(
        mesh.vertices, mesh.faces, mem, None, cam, PoseConfig(backend="torch"), imagenet_features=True
    ).object_score
    with pytest.raises(ValueError, match="init_score"):
        PoseEstimator(mesh.vertices, mesh.faces, mem, None, cam, PoseConfig(init_score="best"))


def test_flip_test_scores_the_mirrored_image_at_the_mirrored_poses():
    """PoseConfig.flip_test: the mirrored image of a left-right symmetric object at pose p shows it
    at flip_poses(p) = (2 pi - a, e, -theta). Features rendered at p from a mirror-symmetric memory,
    then flipped on screen, are such a mirrored image; given as ``mirrored`` beside uninformative
    features, the combined grid must point at p itself (not at its mirror, as scoring the mirrored
    features without the pose mirroring does). Missing or unasked-for mirrored features are refused."""
    import pytest

    mesh = category_cuboid("car")
    cam = Camera.canonical((128, 336), 0.5).for_stride(8)
    sym = mesh.vertices.clone()
    sym[:, 0] = sym[:, 0].abs()  # features that depend on |x| only: a mirror-symmetric memory
    g = torch.Generator().manual_seed(0)
    w = torch.randn(3, 16, generator=g) * 4
    mem = F.normalize(torch.cat([torch.sin(sym @ w), torch.cos(sym @ w)], 1), dim=1)
    gt = make_poses(torch.tensor([math.radians(60.0)]), 0.05, math.radians(25.0), 5.0)
    mirrored = synthetic_feature_maps(mesh, mem, gt, cam, noise=0.0).flip(-1)
    noise = torch.zeros_like(mirrored)  # every pose scores the same on it
    cfg = PoseConfig(steps=0, backend="torch", flip_test=True)
    est = PoseEstimator(mesh.vertices, mesh.faces, mem, None, cam, cfg)
    res = est(noise, mirrored)
    assert math.degrees(pose_error(res.init, gt)) < 10.0  # the grid pose nearest gt: (60, 0, 30) degrees
    plain = PoseEstimator(mesh.vertices, mesh.faces, mem, None, cam, PoseConfig(steps=0, backend="torch"))
    mirror_pose = plain(mirrored).init  # the mirrored features alone show the mirrored pose
    assert math.degrees(pose_error(mirror_pose, gt)) > 60.0
    assert torch.allclose(est.score_grid(noise), plain.score_grid(noise))  # the plain grid is unchanged
    with pytest.raises(ValueError, match="mirrored"):
        est(noise)
    with pytest.raises(ValueError, match="mirrored"):
        plain(noise, mirrored)
    with pytest.raises(ValueError, match="shape"):
        est(noise, mirrored[:, :, :, :-1])
