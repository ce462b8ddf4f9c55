"""nvsm.parallel in one process: the global BatchNorm computes what BatchNorm computes, keeps the
state-dict keys, and nothing is wrapped without a process group. Over two processes:
test_ddp.py."""

from __future__ import annotations

import pytest
import torch

from nvsm.parallel import GlobalBatchNorm, data_parallel, global_batch_norm


def test_global_batch_norm_is_batch_norm_in_one_process():
    """The converted layers keep their state-dict keys and, without a process group, compute what
    BatchNorm computes (torch's and timm's BatchNormAct2d, whose activation follows)."""
    from timm.layers import BatchNormAct2d

    net = torch.nn.Sequential(torch.nn.Conv2d(3, 4, 3), torch.nn.BatchNorm2d(4), BatchNormAct2d(4))
    ref = torch.nn.Sequential(torch.nn.Conv2d(3, 4, 3), torch.nn.BatchNorm2d(4), BatchNormAct2d(4))
    ref.load_state_dict(net.state_dict())
    keys = list(net.state_dict())
    assert global_batch_norm(net) == 2 and global_batch_norm(net) == 0
    assert isinstance(net[1], GlobalBatchNorm) and isinstance(net[2], BatchNormAct2d)
    assert list(net.state_dict()) == keys
    x = torch.randn(2, 3, 9, 9)
    assert torch.equal(net.train()(x), ref.train()(x))
    assert all(torch.equal(a, b) for a, b in zip(net.state_dict().values(), ref.state_dict().values()))
    with pytest.raises(ValueError, match="not a 2-D BatchNorm"):
        global_batch_norm(torch.nn.BatchNorm1d(3))


def test_no_wrapper_in_one_process():
    model = torch.nn.Module()
    model.backbone = torch.nn.Sequential(torch.nn.Conv2d(3, 4, 3), torch.nn.BatchNorm2d(4))
    assert data_parallel(model, "cpu") is None
    assert type(model.backbone[1]) is torch.nn.BatchNorm2d  # left as it was
