import pytest
import torch
import torch.nn.functional as F

from nvsm.memory import ClutterBank, VertexMemory, sample_features


def test_first_update_sets_mean_then_momentum_and_unseen_untouched():
    mem = VertexMemory(3, 4, momentum=0.9)
    before = mem.features.clone()
    e = torch.eye(4)
    feats = torch.stack([e[:3], e[:3]])  # (B=2, V=3, D=4)
    feats[1, 0] = e[3]
    vis = torch.tensor([[True, True, False], [True, False, False]])
    mem.update(feats, vis)
    assert torch.allclose(mem.features[0], F.normalize(e[0] + e[3], dim=0))  # mean over the 2 images seeing it
    assert torch.allclose(mem.features[1], e[1])  # seen once: exactly that feature, not a half
    assert torch.equal(mem.features[2], before[2])  # unseen: unchanged
    assert mem.count.tolist() == [2, 1, 0]
    mem.update(torch.stack([e[:3]]), torch.tensor([[False, True, False]]))
    assert torch.allclose(mem.features[1], e[1])  # same direction stays
    mem.update(torch.stack([e[[2, 2, 2]]]), torch.tensor([[False, True, False]]))
    assert torch.allclose(mem.features[1], F.normalize(0.9 * e[1] + 0.1 * e[2], dim=0))


def test_set_mean_from_anchors():
    mem = VertexMemory(2, 3)
    feats = torch.tensor([[[1.0, 0, 0], [0, 1, 0]], [[0, 0, 1.0], [0, 1, 0]]])
    mem.set_mean(feats, torch.tensor([[True, False], [True, False]]))
    assert torch.allclose(mem.features[0], F.normalize(torch.tensor([1.0, 0, 1]), dim=0))
    assert torch.equal(mem.features[1], torch.zeros(3)) and mem.count.tolist() == [2, 0]


def test_clutter_ring_buffer():
    bank = ClutterBank(size=5, dim=2)
    with pytest.raises(RuntimeError, match="empty"):
        bank.mean()
    bank.push(torch.tensor([[1.0, 0.0]] * 3))
    assert bank.features().shape == (3, 2)  # only written slots count
    assert torch.allclose(bank.mean(), torch.tensor([1.0, 0.0]))
    bank.push(torch.tensor([[0.0, 1.0]] * 4))  # wraps around: 2 old + ... overwritten
    assert bank.features().shape == (5, 2)
    assert int((bank.features()[:, 1] == 1).sum()) == 4
    bank.push(torch.tensor([[0.0, 2.0]] * 9))
    assert torch.allclose(bank.mean(), torch.tensor([0.0, 1.0]))


def test_sample_features_bilinear_at_cell_centres():
    fmap = F.normalize(torch.randn(1, 6, 4, 5), dim=1)
    stride = 8
    uv = torch.tensor([[[8 * 2 + 4.0, 8 * 1 + 4.0], [8 * 0 + 4.0, 8 * 3 + 4.0]]])  # centres of cells (1,2), (3,0)
    out = sample_features(fmap, uv, stride)
    assert torch.allclose(out[0, 0], fmap[0, :, 1, 2], atol=1e-6)
    assert torch.allclose(out[0, 1], fmap[0, :, 3, 0], atol=1e-6)
    mid = sample_features(fmap, torch.tensor([[[8 * 2 + 8.0, 8 * 1 + 4.0]]]), stride)  # between (1,2) and (1,3)
    assert torch.allclose(mid[0, 0], F.normalize(fmap[0, :, 1, 2] + fmap[0, :, 1, 3], dim=0), atol=1e-6)
