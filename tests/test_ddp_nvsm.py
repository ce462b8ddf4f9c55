"""NVSM over 2 gloo processes: eq. 7, the matching over the unlabelled pool and the refinement split
over the ranks give what one process gives."""

import math
import os
import socket

import pytest
import torch
import torch.multiprocessing as mp
import torch.nn.functional as F

from nvsm import dist
from nvsm.geometry import Camera, make_poses
from nvsm.mesh import make_cuboid
from nvsm.nvsm import (
    anchor_mesh_features,
    anchor_mesh_features_ranks,
    pool_match_scores,
    refine_owned,
    score_poses,
    synthesis_poses,
)
from nvsm.render import render_features


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _worker(rank: int, world: int, port: int, job: str, out: str) -> None:
    """One rank: start the gloo group from torchrun's variables, run ``job``, save its result."""
    os.environ.update(
        {
            "RANK": str(rank),
            "LOCAL_RANK": str(rank),
            "WORLD_SIZE": str(world),
            "MASTER_ADDR": "127.0.0.1",
            "MASTER_PORT": str(port),
            "OMP_NUM_THREADS": "1",
        }
    )
    torch.set_num_threads(1)
    dist.init_from_env("cpu")
    try:
        torch.save(JOBS[job](), os.path.join(out, f"rank{rank}.pt"))
    finally:
        dist.shutdown()


def spawn(job: str, tmp_path, world: int = 2) -> list:
    """Run ``job`` on ``world`` gloo ranks; returns each rank's result."""
    mp.spawn(_worker, args=(world, free_port(), job, str(tmp_path)), nprocs=world, join=True)
    return [torch.load(tmp_path / f"rank{r}.pt", weights_only=False) for r in range(world)]


# --------------------------------------------------------------------------------- a tiny scene


def scene():
    """Mesh, crop and grid cameras, known vertex features, 3 anchors (their rendered maps) and a
    pool of 5 noisy rendered maps (5 = 3 + 2: unequal shares on 2 ranks)."""
    mesh = make_cuboid((-0.22, 0.22), (-0.5, 0.5), (0.0, 0.3), n_vertices=300)
    crop = Camera(750.0, (64, 168))
    grid = crop.for_stride(8)
    g = torch.Generator().manual_seed(0)
    w = torch.randn(3, 8, generator=g) * 3.0
    sigma = F.normalize(torch.cat([torch.sin(mesh.vertices @ w), torch.cos(mesh.vertices @ w)], 1), dim=1)

    def maps(az, noise):
        poses = make_poses(az, torch.full_like(az, 0.2), torch.zeros_like(az), 5.0)
        ren = render_features(mesh.vertices, mesh.faces, sigma, poses, grid, backend="torch")
        f = ren.features.permute(0, 3, 1, 2)
        return poses, F.normalize(f + noise * torch.randn(f.shape, generator=g), dim=1)

    a_poses, a_maps = maps(torch.tensor([0.3, 2.0, 4.1]), 0.05)
    p_poses, p_maps = maps(torch.tensor([0.5, 1.9, 3.0, 4.0, 5.5]), 0.3)
    principal = torch.tensor([[84.0, 32.0]] * 3, dtype=torch.float64)
    return mesh, crop, grid, sigma, a_poses, a_maps, principal, p_maps


class Maps(torch.utils.data.Dataset):
    """Feature maps served as dataset items ``(map,)`` (what :func:`nvsm.train.extract` reads)."""

    def __init__(self, maps):
        self.maps = maps

    def __len__(self):
        return self.maps.shape[0]

    def __getitem__(self, i):
        return (self.maps[i],)


def features(data, flip):
    x = torch.stack([data[i][0] for i in range(len(data))])
    return x.flip(-1) if flip else x


def fake_refine(poses, fmaps):
    """A stand-in refinement whose result depends on each pose and its own image's map."""
    return poses + fmaps.flatten(1).sum(1, keepdim=True)


def matching_job():
    """This rank's eq. 7, pool scores and refined poses, each from its share only."""
    mesh, crop, grid, _, a_poses, a_maps, principal, p_maps = scene()
    poses = torch.cat([a_poses, a_poses])  # "mirrored" copies: the flipped maps with the same poses
    sigma, seen = anchor_mesh_features_ranks(
        features, Maps(a_maps), poses.double(), torch.cat([principal, principal]), mesh, crop, 8, flip=True
    )
    syn, _ = synthesis_poses(a_poses, 20.0)
    share = dist.shard(p_maps.shape[0])
    mine = p_maps[share.start : share.stop]
    scores = pool_match_scores(mesh.vertices, mesh.faces, sigma, syn, grid, mine, p_maps.shape[0])
    index = torch.tensor([0, 2, 3, 4])  # sorted, as pseudo-labels are; rank 0 owns 0-2, rank 1 3-4
    refined = refine_owned(index, syn[:4].clone(), mine, p_maps.shape[0], fake_refine)
    return {"sigma": sigma, "seen": seen, "scores": scores, "refined": refined, "share": len(share)}


JOBS = {"matching": matching_job}


def test_sharded_matching_equals_one_process(tmp_path):
    mesh, crop, grid, _, a_poses, a_maps, principal, p_maps = scene()
    fa = torch.cat([a_maps, a_maps.flip(-1)])
    sigma, seen = anchor_mesh_features(
        fa, torch.cat([a_poses, a_poses]).double(), torch.cat([principal, principal]), mesh, crop, 8
    )
    syn, _ = synthesis_poses(a_poses, 20.0)
    scores = score_poses(mesh.vertices, mesh.faces, sigma, syn, grid, p_maps)
    refined = fake_refine(syn[:4], p_maps[[0, 2, 3, 4]])
    one = matching_job()  # no process group: the one-process path is the function on everything
    assert torch.equal(one["sigma"], sigma) and torch.equal(one["scores"], scores) and one["share"] == 5
    ranks = spawn("matching", tmp_path)
    assert [r["share"] for r in ranks] == [3, 2]
    for r in ranks:  # every rank holds the whole result, equal to one process's to float tolerance
        assert torch.equal(r["seen"], seen)
        assert torch.allclose(r["sigma"], sigma, atol=1e-6)
        assert r["scores"].shape == scores.shape == (3 * 5, 5)
        finite = torch.isfinite(scores)
        assert torch.equal(torch.isfinite(r["scores"]), finite)
        assert torch.allclose(r["scores"][finite], scores[finite], atol=1e-5)
        assert torch.equal(r["scores"].argmax(0), scores.argmax(0))
        assert torch.allclose(r["refined"], refined, atol=1e-4)
    assert not math.isclose(float(ranks[0]["refined"][3, 0]), float(syn[3, 0]))  # the refinement did something


def test_sharded_steps_refuse_bad_shares():
    mesh, _, grid, sigma, a_poses, _, _, p_maps = scene()
    with pytest.raises(ValueError, match="fmaps: this rank's share of the pool has 5 images, got 3"):
        pool_match_scores(mesh.vertices, mesh.faces, sigma, a_poses, grid, p_maps[:3], 5)
    for index in ([0, 5], [2, 1], [-1, 0]):
        with pytest.raises(ValueError, match="index: pseudo-labels' pool indices must be sorted"):
            refine_owned(torch.tensor(index), a_poses[:2], p_maps, 5, fake_refine)
    with pytest.raises(ValueError, match="poses"):
        refine_owned(torch.tensor([0, 1]), a_poses[:1], p_maps, 5, fake_refine)
