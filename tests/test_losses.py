import math

import pytest
import torch

from nvsm.losses import vertex_contrastive_loss, vertex_contrastive_terms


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


# ------------------------------------------------------------------------------ gradients


def test_gradcheck_contrastive_terms_in_double():
    """Both terms' analytic gradients equal finite differences with respect to the vertex features and
    the background features (the only inputs with gradients), with some neighbours excluded (``-inf``
    logits) and a clutter bank: a wrong backward through the masking or the clutter offset fails."""
    g = torch.Generator().manual_seed(0)
    b, v, d = 2, 5, 6
    mem = torch.nn.functional.normalize(torch.randn(v, d, generator=g, dtype=torch.float64), dim=1)
    clutter = torch.nn.functional.normalize(torch.randn(3, d, generator=g, dtype=torch.float64), dim=1)
    feats = torch.randn(b, v, d, generator=g, dtype=torch.float64, requires_grad=True)
    bg = torch.randn(b, 4, d, generator=g, dtype=torch.float64, requires_grad=True)
    uv = torch.tensor([[0.0, 0.0], [10.0, 0.0], [100.0, 0.0], [105.0, 5.0], [300.0, 0.0]], dtype=torch.float64)
    uv = uv.expand(b, -1, -1)
    vis = torch.tensor([[True, True, True, True, False], [True, False, True, True, True]])

    def terms(f, bgf):
        ce, rep, _ = vertex_contrastive_terms(f, vis, mem, uv, clutter, bgf, 0.5, 20.0, 5e-3, 0.1)
        return ce, rep

    assert torch.autograd.gradcheck(terms, (feats, bg))

    def loss(f, bgf):
        return vertex_contrastive_loss(f, vis, mem, uv, clutter, bgf, temperature=0.5, radius=20.0)[0]

    assert torch.autograd.gradcheck(loss, (feats, bg))
    # the neighbour exclusion is active here: a radius that excludes nothing gives another loss
    assert loss(feats, bg).item() != pytest.approx(
        vertex_contrastive_loss(feats, vis, mem, uv, clutter, bg, temperature=0.5, radius=0.0)[0].item()
    )
