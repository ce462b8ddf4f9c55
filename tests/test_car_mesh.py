"""The car-shaped neural mesh (nvsm.mesh kind="car", nvsm.data.shapes) and the front/back decision
(nvsm.frontback): known shapes, the real car models' measured asymmetry, and a --mesh car run on a
tiny procedural dataset that trains, saves, loads and predicts."""

import json
import math

import numpy as np
import pytest
import torch

from common import train_flags
from nvsm import frontback
from nvsm import mesh as M
from nvsm.cli import main
from nvsm.data import assets as A
from nvsm.data import shapes
from nvsm.data.format import Dataset
from nvsm.data.synth import SynthConfig, split_instances
from nvsm.geometry import Camera, make_poses, pose_error, project_points
from nvsm.model import ModelConfig, PoseModel
from nvsm.pose import PoseConfig, PoseEstimator
from nvsm.render import get_rasterizer, render_features

CAR_BOX = ((-0.22, 0.22), (-0.5, 0.5), (-0.16, 0.16))


def box_shape(lo, hi):
    """A closed box ``lo..hi`` as (vertices, faces) (12 triangles)."""
    c = M.make_cuboid(*zip(lo, hi), n_vertices=8)
    return c.vertices.numpy(), c.faces.numpy()


def silhouette_iou(mesh, az0, az1, elevation_deg=15.0):
    """IoU of the mesh's silhouettes at azimuths ``az0`` and ``az1`` (a 128 x 336 crop, focal 1500)."""
    cam = Camera(1500.0, (128, 336))
    poses = make_poses(torch.tensor([az0, az1]), math.radians(elevation_deg), 0.0, 5.0)
    uv, depth = project_points(mesh.vertices, poses, cam)
    m = get_rasterizer("torch").face_index(uv, depth, mesh.faces, cam.image_size) >= 0
    return float((m[0] & m[1]).sum() / (m[0] | m[1]).sum())


def test_radial_scales_of_known_shapes():
    cub = M.make_cuboid(*CAR_BOX, n_vertices=300)
    same = M.radial_mean_surface(cub, [box_shape((-0.22, -0.5, -0.16), (0.22, 0.5, 0.16))], smooth=0)
    # the model is the box itself: every vertex stays (the cone's farthest sample is at or beyond the box)
    assert same.shape == (cub.n_vertices,) and np.allclose(same, 1.0, atol=0.02)
    # a model half as long at the front (y < 0): the front sheet's centre moves in to half its distance
    short = M.radial_mean_surface(cub, [box_shape((-0.22, -0.25, -0.16), (0.22, 0.5, 0.16))], smooth=0)
    v = cub.vertices.numpy()
    front_centre = (cub.sheet.numpy() == 2) & (np.abs(v[:, 0]) < 0.05) & (np.abs(v[:, 2]) < 0.05)
    back_centre = (cub.sheet.numpy() == 3) & (np.abs(v[:, 0]) < 0.05) & (np.abs(v[:, 2]) < 0.05)
    assert front_centre.any() and np.allclose(short[front_centre], 0.5, atol=0.03)
    assert np.allclose(short[back_centre], 1.0, atol=0.02)
    # the mean of the two models: the front halfway between
    both = M.radial_mean_surface(
        cub,
        [box_shape((-0.22, -0.5, -0.16), (0.22, 0.5, 0.16)), box_shape((-0.22, -0.25, -0.16), (0.22, 0.5, 0.16))],
        smooth=0,
    )
    assert np.allclose(both[front_centre], 0.75, atol=0.03)
    # deterministic, and the deformed mesh stays closed: duplicated edge vertices move alike
    assert np.array_equal(both, M.radial_mean_surface(cub, [box_shape((-0.22, -0.5, -0.16), (0.22, 0.5, 0.16)),
                                                             box_shape((-0.22, -0.25, -0.16), (0.22, 0.5, 0.16))],
                                                       smooth=0))  # fmt: skip
    car = M.build_mesh(CAR_BOX, 300, "car", both)
    key = np.round(cub.vertices.numpy(), 6)
    _, inv = np.unique(key, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    pos = car.vertices.numpy()
    for u in np.unique(inv[np.bincount(inv)[inv] > 1])[:50]:
        assert np.ptp(pos[inv == u], axis=0).max() < 1e-6
    assert torch.equal(car.faces, cub.faces) and car.kind == "car"
    assert M.CuboidMesh.from_dict(json.loads(json.dumps(car.to_dict()))).vertices.allclose(car.vertices)


def test_build_mesh_refuses_bad_descriptions():
    with pytest.raises(ValueError, match="mesh"):
        M.build_mesh(CAR_BOX, 300, "sphere")
    with pytest.raises(ValueError, match="radial"):
        M.build_mesh(CAR_BOX, 300, "car")
    with pytest.raises(ValueError, match="radial"):
        M.build_mesh(CAR_BOX, 300, "car", [1.0, 1.0])
    with pytest.raises(ValueError, match="mesh_radial"):
        ModelConfig(category="car", cuboid_ranges=CAR_BOX, crop_size=(64, 168), focal=750.0, mesh="car")


def torcs_training_shapes():
    """The rendered benchmark's training car models (the default `nvsm data synth` split), or skip."""
    specs = A.list_instances("car")
    if len(specs) < 6 or A.missing_requirements(["car"]):
        pytest.skip("the TORCS car models are not installed (nvsm data install)")
    names = [s.name for s in specs]
    train, _ = split_instances(names, SynthConfig(), "car")
    return [(m.vertices, m.faces) for m in (A.load_instance(specs[i]) for i in train)]


@pytest.mark.slow
def test_the_car_mesh_of_the_torcs_models_is_not_the_same_both_ways_round():
    models = torcs_training_shapes()
    ranges = M.cuboid_dimensions_from_points([v for v, _ in models])
    cub = M.make_cuboid(*ranges)
    car = M.build_mesh(ranges, 1000, "car", M.radial_mean_surface(cub, models))
    # measured: the cuboid's silhouettes at azimuth 0 and pi (elevation 15) overlap by 0.999 of their
    # union (0.989 at 45 / 225 degrees), the car mesh's by 0.80 (0.78): bonnet against boot
    assert silhouette_iou(cub, 0.0, math.pi) > 0.98
    assert silhouette_iou(cub, math.pi / 4, 5 * math.pi / 4) > 0.98
    assert silhouette_iou(car, 0.0, math.pi) < 0.85
    assert silhouette_iou(car, math.pi / 4, 5 * math.pi / 4) < 0.85
    # its front/back asymmetry: the mean radial gap between a vertex and its y-mirror's ray
    c = M.box_centre(ranges)
    rel = car.vertices.double().numpy() - c
    mirror = rel * np.array([1.0, -1.0, 1.0])
    r_dir = rel / np.linalg.norm(rel, axis=1, keepdims=True)
    m_dir = mirror / np.linalg.norm(mirror, axis=1, keepdims=True)
    nearest = np.argmax(m_dir @ r_dir.T, axis=1)
    gap = np.abs(np.linalg.norm(rel, axis=1) - np.linalg.norm(rel[nearest], axis=1)).mean()
    assert gap > 0.03  # measured 0.044 (object units: the car is 1 long); the cuboid's is 0


def pose_model_car(tmp_path):
    ranges = CAR_BOX
    cub = M.make_cuboid(*ranges, n_vertices=300)
    radial = M.radial_mean_surface(cub, [box_shape((-0.22, -0.25, -0.16), (0.22, 0.5, 0.16))])
    return ModelConfig(
        category="car",
        cuboid_ranges=ranges,
        crop_size=(128, 336),
        focal=1500.0,
        dim=16,
        n_vertices=300,
        mesh="car",
        mesh_radial=tuple(radial.tolist()),
    )


def test_front_back_decision_turns_a_car_read_the_wrong_way_round():
    """Features rendered from the car-shaped mesh at a known pose: the prediction turned by pi (the
    wrong way round) is refined back to the truth by the decision, and a right prediction is kept."""
    torch.manual_seed(0)
    mcfg = pose_model_car(None)
    mesh = M.build_mesh(mcfg.cuboid_ranges, mcfg.n_vertices, "car", mcfg.mesh_radial)
    grid = Camera(mcfg.focal, mcfg.crop_size).for_stride(8)
    feats = torch.nn.functional.normalize(torch.randn(mesh.n_vertices, 16), dim=1)
    truth = make_poses(torch.tensor([0.6]), math.radians(10), 0.0, 5.0)
    fmap = render_features(mesh.vertices, mesh.faces, feats, truth, grid, backend="torch").features
    if fmap.shape[-1] == 16:  # (B, h, w, C) -> (B, C, h, w)
        fmap = fmap.permute(0, 3, 1, 2)
    fmap = torch.nn.functional.normalize(fmap + 1e-3, dim=1)
    est = PoseEstimator(mesh.vertices, mesh.faces, feats, None, grid, PoseConfig(steps=20, backend="torch"))
    wrong = frontback.twin_poses(truth)[:, 0]
    _, wrong_loss, _ = est.refine(fmap, wrong, steps=0)
    poses, loss, turned = frontback.decide(est, fmap, wrong, wrong_loss)
    assert int(turned[0]) == 1 and float(loss[0]) < float(wrong_loss[0])
    assert math.degrees(float(pose_error(poses.double(), truth.double())[0])) < 10.0
    _, right_loss, _ = est.refine(fmap, truth, steps=0)
    _, _, kept = frontback.decide(est, fmap, truth, right_loss, diagonal=True)
    assert int(kept[0]) == 0
    # wired into the estimator: PoseConfig.frontback reports what it turned
    res = PoseEstimator(
        mesh.vertices, mesh.faces, feats, None, grid, PoseConfig(steps=5, backend="torch", frontback=True)
    )(fmap)
    assert res.turned is not None and res.turned.shape == (1,)


@pytest.mark.slow
def test_a_car_mesh_run_trains_saves_loads_and_predicts(tiny_data, tmp_path, monkeypatch):
    monkeypatch.setenv("NVSM_CACHE", str(tmp_path / "cache"))
    run = tmp_path / "run"
    args = ["train", "--method", "nemo", "--data", str(tiny_data), "--category", "car", "--out", str(run)]
    args += ["--mesh", "car", "--epochs", "1", *train_flags(batch_size=8), "--no-progress"]
    assert main(args) == 0
    assert len(list((tmp_path / "cache" / "meshes").glob("car-*.json"))) == 1  # computed once, cached
    conf = json.loads((run / "config.json").read_text())
    assert conf["train"]["mesh"] == "car" and conf["model"]["mesh"] == "car"

    stored = json.loads((run / "config.json").read_text())["model"]
    # the same settings build the same mesh again (deterministic: computed afresh without the cache)
    again = shapes.mesh_radial_for(Dataset(tiny_data), "car", stored["cuboid_ranges"], 300, tmp_path / "c2")
    assert np.allclose(again, stored["mesh_radial"], atol=1e-6)

    # a loaded run needs neither the models nor the cache: the shape is in model.pt
    def no_models(*a, **k):
        raise AssertionError("the loaded model read the training models")

    monkeypatch.setattr(shapes, "training_shapes", no_models)
    monkeypatch.setenv("NVSM_CACHE", str(tmp_path / "empty"))
    model, _ = PoseModel.load(run / "model.pt", method="nemo", category="car")
    assert model.mesh.kind == "car" and torch.equal(model.mesh.vertices, model.vertices)
    cub = M.make_cuboid(*model.config.cuboid_ranges, n_vertices=300)
    assert model.mesh.n_vertices == cub.n_vertices and not torch.allclose(model.mesh.vertices, cub.vertices)
    split = Dataset(tiny_data).split("car", "test")
    img = split.image_path(split.records[0])
    assert main(["predict", "--run", str(run), str(img), "--front-back", "--no-progress"]) == 0
    ev = ["eval", "--run", str(run), "--data", str(tiny_data), "--steps", "2", "--front-back", "--no-progress"]
    assert main(ev) == 0
    res = json.loads((run / "eval_ds_test_default_steps2_fb.json").read_text())
    assert res["pose_config"]["frontback"] and res["n_images"] == 12
    rows = res["predictions"]
    assert all("frontback_turned" in r for r in rows)
    assert res["frontback"]["n_turned"] == sum(r["frontback_turned"] > 0 for r in rows)
    for r in rows:  # a turned row records its error before the decision, a kept one does not
        assert ("error_deg_before_frontback" in r) == (r["frontback_turned"] > 0)
