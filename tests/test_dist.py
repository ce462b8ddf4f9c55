"""nvsm.dist: shards and the one-process behaviour of the collectives."""

import pytest
import torch

from nvsm import dist


@pytest.mark.parametrize("n,world", [(0, 1), (5, 1), (5, 2), (7, 3), (2, 4)])
def test_shards_concatenate_to_range_and_differ_by_at_most_one(n, world):
    shards = [dist.shard(n, r, world) for r in range(world)]
    assert [i for s in shards for i in s] == list(range(n))
    sizes = [len(s) for s in shards]
    assert max(sizes) - min(sizes) <= 1
    assert sizes == sorted(sizes, reverse=True)


def test_shard_rejects_rank_outside_world():
    with pytest.raises(ValueError, match="rank 2 outside a world of 2"):
        dist.shard(4, 2, 2)


def test_one_process_collectives_return_their_input():
    t = torch.arange(6.0).reshape(3, 2)
    assert not dist.is_distributed() and dist.rank() == 0 and dist.world_size() == 1 and dist.is_main()
    assert dist.all_reduce_sum(t.clone()).equal(t)
    assert dist.all_gather_cat(t).equal(t)
    assert dist.all_gather_objects({"a": 1}) == [{"a": 1}]
    assert dist.broadcast_object([3]) == [3]
    assert dist.rank_seed(5) == 5 and dist.rank_seed(5, 1) != 5


def test_comm_device_sends_cpu_tensors_through_the_gpu_under_nccl(monkeypatch):
    """NCCL takes CUDA tensors only: under it a CPU tensor's collective goes through this rank's GPU
    (the backend is faked: no GPU or second process is needed to check the choice)."""
    t = torch.zeros(2)
    assert dist.comm_device(t) == t.device  # no process group
    monkeypatch.setattr(dist, "is_distributed", lambda: True)
    monkeypatch.setattr(dist.td, "get_backend", lambda: "gloo")
    assert dist.comm_device(t) == torch.device("cpu")
    monkeypatch.setattr(dist.td, "get_backend", lambda: "nccl")
    monkeypatch.setattr(dist.torch.cuda, "current_device", lambda: 1)
    assert dist.comm_device(t) == torch.device("cuda", 1)
