import math

import pytest
import torch

from nvsm.losses import vertex_contrastive_loss


def setup(v=4, b=1):
    mem = torch.eye(v, 8)[:, :8] if v <= 8 else torch.nn.functional.normalize(torch.randn(v, 8), dim=1)
    feats = mem.expand(b, -1, -1).clone().requires_grad_(True)
    uv = torch.stack([torch.arange(v) * 100.0, torch.zeros(v)], -1).expand(b, -1, -1)
    vis = torch.ones(b, v, dtype=torch.bool)
    return mem, feats, uv, vis


def test_known_answer_orthonormal_bank():
    mem, feats, uv, vis = setup()
    t = 0.5
    loss, st = vertex_contrastive_loss(feats, vis, mem, uv, temperature=t, radius=1.0)
    want = -math.log(math.exp(1 / t) / (math.exp(1 / t) + 3 * math.exp(0.0)))
    assert loss.item() == pytest.approx(want, rel=1e-5)
    assert st["vertex_accuracy"] == 1.0


def test_neighbours_are_excluded_and_clutter_is_down_weighted():
    mem, feats, uv, vis = setup()
    loss, _ = vertex_contrastive_loss(feats, vis, mem, uv, radius=1000.0)  # everyone is a neighbour
    assert loss.item() == pytest.approx(0.0, abs=1e-6)
    t, w = 0.5, 5e-3
    clutter = mem[:1].clone()  # a clutter feature identical to vertex 0's
    loss, _ = vertex_contrastive_loss(
        feats, vis, mem, uv, clutter=clutter, radius=1000.0, temperature=t, clutter_weight=w
    )
    # vertex 0: -log(e^{1/T} / (e^{1/T} + w e^{1/T})); others: -log(e^{1/T} / (e^{1/T} + w))
    want = (math.log(1 + w) + 3 * math.log(1 + w * math.exp(-1 / t))) / 4
    assert loss.item() == pytest.approx(want, rel=1e-4)


def test_only_visible_rows_count_and_gradients_reach_features_only():
    mem, feats, uv, vis = setup(b=2)
    vis = vis.clone()
    vis[1] = False
    mem = mem.clone().requires_grad_(True)
    bg = torch.nn.functional.normalize(torch.randn(2, 3, 8), dim=-1).requires_grad_(True)
    loss, st = vertex_contrastive_loss(feats, vis, mem, uv, background=bg, radius=1.0)
    loss.backward()
    assert feats.grad[1].abs().sum() == 0 and feats.grad[0].abs().sum() > 0
    assert mem.grad is None and bg.grad is not None
    assert "background" in st
    with pytest.raises(ValueError, match="visible"):
        vertex_contrastive_loss(feats, torch.zeros(2, 4, dtype=torch.bool), mem, uv)
    with pytest.raises(ValueError, match="memory"):
        vertex_contrastive_loss(feats, vis, mem[:3], uv)
