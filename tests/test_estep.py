"""NVSM's E-step as an object (nvsm.nvsm.EStep): each step on a tiny scene with a known answer
(maps rendered from known vertex features at known poses), the whole round, its record, and the
M-step's stage."""

import math
from types import SimpleNamespace

import pytest
import torch
import torch.nn.functional as F

from nvsm.data.format import Annotation
from nvsm.geometry import Camera, make_poses, pose_error
from nvsm.memory import VertexMemory
from nvsm.mesh import make_cuboid
from nvsm.nvsm import (
    Anchors,
    ERound,
    EStep,
    NVSMConfig,
    PseudoLabels,
    anchor_mesh_features,
    round_record,
    synthesis_poses,
)
from nvsm.nvsm.em import round_stage
from nvsm.render import render_features

POOL_AZ = [0.3, 0.5, 1.9, 2.0, 3.0, 4.1, 5.5]
"""The pool's azimuths (radians); the anchors sit at 0.3, 2.0 and 4.1, so every pool image lies
within 0.7 rad of one."""


class Maps(torch.utils.data.Dataset):
    """Feature maps served as dataset items ``(map,)`` (what :func:`nvsm.train.extract` reads; also
    used by ``test_ddp_nvsm.py``)."""

    def __init__(self, maps):
        self.maps = maps

    def __len__(self):
        return self.maps.shape[0]

    def __getitem__(self, i):
        return (self.maps[i],)


def record(i: int, pose=None) -> Annotation:
    """A pool record ``p{i}`` with ``pose`` (4 numbers) or, without one, no label."""
    a, e, t, d = pose if pose is not None else (None, None, None, 5.0)
    return Annotation(
        id=f"p{i}",
        image="",
        category="car",
        azimuth=a,
        elevation=e,
        theta=t,
        distance=d,
        focal=750.0,
        principal=[84.0, 32.0],
        bbox=[0.0, 0.0, 168.0, 64.0],
        height=64,
        width=168,
        instance="a",
        source="synthetic",
        label="pose" if pose is not None else "none",
    )


def identity_features(data, flip=False, desc="features"):
    """A stand-in for :func:`nvsm.train.extract`: the items' maps themselves (mirrored with ``flip``)."""
    x = torch.stack([data[i][0] for i in range(len(data))])
    return x.flip(-1) if flip else x


@pytest.fixture(scope="module")
def scene():
    mesh = make_cuboid((-0.22, 0.22), (-0.5, 0.5), (0.0, 0.3), n_vertices=300)
    crop = Camera(750.0, (64, 168))
    g = torch.Generator().manual_seed(0)
    w = torch.randn(3, 8, generator=g) * 3.0
    sigma = F.normalize(torch.cat([torch.sin(mesh.vertices @ w), torch.cos(mesh.vertices @ w)], 1), dim=1)

    def maps(az, noise):
        poses = make_poses(torch.tensor(az), 0.2, 0.0, 5.0)
        ren = render_features(mesh.vertices, mesh.faces, sigma, poses, crop.for_stride(8), backend="torch")
        f = ren.features.permute(0, 3, 1, 2)
        return poses, F.normalize(f + noise * torch.randn(f.shape, generator=g), dim=1)

    a_poses, a_maps = maps([0.3, 2.0, 4.1], 0.02)
    p_poses, p_maps = maps(POOL_AZ, 0.05)
    principal = torch.tensor([[84.0, 32.0]] * 3, dtype=torch.float64)
    return dict(
        mesh=mesh, crop=crop, sigma=sigma, a_poses=a_poses, a_maps=a_maps, principal=principal, p_poses=p_poses
    ) | dict(p_maps=p_maps)


def estep(scene, **kw) -> EStep:
    ncfg = NVSMConfig(**{"elevation_offsets_deg": (0.0,), "refine_steps": 0, **kw})
    anchors = Anchors(Maps(scene["a_maps"]), scene["a_poses"].double(), scene["principal"], flip=False)
    return EStep(ncfg, scene["mesh"], scene["crop"], 8, anchors=anchors, pool=Maps(scene["p_maps"]))


def test_mesh_features_recover_the_rendered_features(scene):
    es = estep(scene)
    sigma, seen = es.anchor_features(identity_features)
    want = anchor_mesh_features(
        scene["a_maps"], scene["a_poses"].double(), scene["principal"], scene["mesh"], scene["crop"], 8
    )
    assert torch.equal(sigma, want[0]) and torch.equal(seen, want[1])  # eq. 7 over the ranks: one process's
    vis = seen > 0
    assert vis.sum() > 100 and torch.all(sigma[~vis] == 0)
    assert (sigma[vis] * scene["sigma"][vis]).sum(1).median() > 0.95  # the features the maps were rendered with
    direct, _ = es.mesh_features(scene["a_maps"], scene["a_poses"], scene["principal"])
    assert torch.equal(direct, sigma)


def test_bank_features_leave_unseen_vertices_at_zero():
    mem = VertexMemory(4, 3)
    mem.features.copy_(F.normalize(torch.ones(4, 3), dim=1))
    mem.count.copy_(torch.tensor([0, 2, 0, 1]))
    sigma, seen = EStep.bank_features(mem)
    assert torch.equal(seen, torch.tensor([0, 2, 0, 1]))
    assert torch.all(sigma[[0, 2]] == 0) and torch.allclose(sigma[[1, 3]].norm(dim=1), torch.ones(2))


def test_views_are_the_rounds_synthesis_poses(scene):
    es = estep(scene)
    views, grid = es.views(scene["a_poses"], 20.0)
    assert not grid and torch.equal(views, synthesis_poses(scene["a_poses"], 20.0)[0]) and views.shape == (15, 4)
    full, grid = estep(scene, max_views=10).views(scene["a_poses"], 180.0)  # 3 x 36 views > 10: the grid
    assert grid and full.shape == (36 * 4, 4)


def test_match_finds_each_pool_image_at_its_pose(scene):
    es = estep(scene)
    scores = es.match(scene["sigma"], scene["p_poses"], es.pool_features(identity_features))
    assert scores.shape == (len(POOL_AZ), len(POOL_AZ)) and scores.device.type == "cpu"
    assert scores.argmax(1).tolist() == list(range(len(POOL_AZ)))  # view k matches image k best
    assert scores.max() <= 1.0 + 1e-5


def test_calibrate_and_select_known_scores(scene):
    es = estep(scene, tau=0.9, per_pose=1, min_pseudo=0)
    views = scene["p_poses"][:2]
    scores = torch.tensor([[1.0, 0.2, 0.5, 0.0], [0.1, 0.8, 0.95, 0.0]])  # 2 views x 4 images
    best = torch.tensor([1.0, 0.8, 0.95, 0.0])
    assert es.calibrate(scores) == pytest.approx(float(torch.quantile(best, 0.95)))
    pl = es.select(scores, views, 1.0)
    # image 0 goes to view 0 (1.0), image 2 to view 1 (0.95 > 0.9); view 1 keeps its best only
    assert pl.index.tolist() == [0, 2] and pl.view.tolist() == [0, 1] and pl.tau == 0.9
    assert torch.equal(pl.poses, views[[0, 1]])
    assert len(es.select(scores, views, 0.0)) == 0 and len(es.select(scores, views, math.nan)) == 0
    balanced = estep(scene, balance_views=1, tau_min=0.5).select(scores, views, 1.0)  # the best per 8-bin view
    assert balanced.index.tolist() == [0, 2]


def test_refine_moves_a_label_towards_the_true_pose(scene):
    fmaps = scene["p_maps"]
    true = scene["p_poses"][[2]]
    start = true.clone()
    start[:, 0] += 0.15  # about 9 degrees off
    labels = PseudoLabels(torch.tensor([2]), start.clone(), torch.ones(1), torch.zeros(1, dtype=torch.long), 0.9)
    assert torch.equal(estep(scene).refine(labels, fmaps, scene["sigma"], None).poses, start)  # refine_steps=0
    out = estep(scene, refine_steps=30).refine(labels, fmaps, scene["sigma"], None)
    assert out is labels
    before, after = (float(pose_error(p.double(), true.double())[0]) for p in (start, out.poses))
    assert after < 0.5 * before


def test_mirror_check_off_returns_the_labels(scene):
    labels = PseudoLabels(torch.tensor([0]), scene["p_poses"][:1], torch.ones(1), torch.zeros(1).long(), 0.9)
    assert estep(scene).mirror_check(labels, identity_features, scene["sigma"], scene["p_poses"], 0) is labels


def test_a_whole_round_labels_the_pool_at_its_poses(scene):
    es = estep(scene, tau=0.8, min_pseudo=0, refine_steps=0)
    er = es.run(0, 180.0, identity_features, imagenet=True)  # every azimuth around every anchor
    assert isinstance(er, ERound) and er.round == 1 and er.features == "imagenet" and not er.on_grid
    assert er.views.shape == (3 * 36, 4) and er.scores.shape == (108, len(POOL_AZ))
    assert len(er.labels) >= 4 and er.reference > 0
    err = pose_error(er.labels.poses.double(), scene["p_poses"][er.labels.index].double())
    assert float(err.max()) < math.radians(11)  # every pseudo-label within a synthesis step of the truth
    # later rounds take the learned bank instead of eq. 7
    bank = (scene["sigma"], torch.ones(scene["sigma"].shape[0], dtype=torch.long))
    er2 = es.run(1, 40.0, identity_features, imagenet=False, bank=bank)
    assert er2.round == 2 and er2.features == "trained" and torch.equal(er2.sigma, scene["sigma"])
    bare = EStep(es.ncfg, scene["mesh"], scene["crop"])  # the steps on tensors work without them; a round does not
    with pytest.raises(ValueError, match="needs the labelled views"):
        bare.run(0, 40.0, identity_features, imagenet=True)


def test_the_rounds_record(scene):
    pool = [record(i, scene["p_poses"][i].tolist() if i < 2 else None) for i in range(3)]
    labels = PseudoLabels(
        torch.tensor([0, 2]), scene["p_poses"][[0, 1]], torch.tensor([1.0, 0.95]), torch.tensor([0, 1]), 0.9
    )
    views = scene["p_poses"][:2]
    er = ERound(
        1, 20.0, "imagenet", scene["sigma"], torch.ones(300).long(), views, False, torch.rand(2, 3), 0.5, labels
    )
    rec = round_record(er, pool, warmup_steps=3)
    row = rec.row
    assert row["round"] == 1 and row["warmup_steps"] == 3 and row["n_pseudo"] == 2 and row["pool"] == 3
    assert row["pseudo_acc_pi_6"] == 1.0 and row["pseudo_median_error_deg"] == pytest.approx(0.0, abs=1e-3)
    assert [p["id"] for p in rec.file["pseudo_labels"]] == ["p0", "p2"]
    assert rec.file["pseudo_labels"][1]["error_deg"] is None  # p2 has no ground truth
    assert [r.id for r in rec.pseudo] == ["p0", "p2"] and rec.pseudo[1].pose == pytest.approx(views[1].tolist())


def test_round_stage_weights_the_labelled_images(tmp_path):
    class Inp:  # the inputs round_stage reads (a split that is never read: no item is drawn)
        split, cache, ranges = SimpleNamespace(root=tmp_path), {}, [10.0, 20.0]
        anchors = [record(i, [0.0, 0.0, 0.0, 5.0]) for i in range(3)]

    from nvsm.train import TrainConfig

    cfg = TrainConfig(data=str(tmp_path), category="car", batch_size=4)
    pseudo = [record(i, [0.0, 0.0, 0.0, 5.0]) for i in range(270)]
    st = round_stage(cfg, NVSMConfig(anchor_fraction=0.1), Inp(), pseudo, 1)
    # 3 labelled images weighted to a tenth of the draws: 0.1 * 270 / (0.9 * 3) = 10 each
    assert st.weights[:3].tolist() == [10.0] * 3 and st.weights[3:].eq(1.0).all() and len(st.weights) == 273
    assert st.seed == cfg.seed + 2000 and st.batch_size == 4 and "round 2/2" in st.desc
    few = round_stage(cfg, NVSMConfig(anchor_fraction=0.1), Inp(), pseudo[:9], 0)
    assert few.weights.eq(1.0).all()  # their natural share is already more than a tenth
