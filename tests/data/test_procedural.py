"""nvsm.data.procedural: the parametric fallback vehicles: their parts' counts, closed surfaces, the
canonical frame (centred, longest extent 1, length along y), one colour per part, seeded."""

from __future__ import annotations

import numpy as np
import pytest

from nvsm.data.procedural import N_INSTANCES, procedural_instances

BOX = (8, 12)  # vertices, triangles
CYLINDER = (2 * 16 + 2, 4 * 16)  # two rings of 16, two cap centres; sides and caps
PARTS = {"car": [BOX, BOX] + [CYLINDER] * 4, "aeroplane": [CYLINDER] + [BOX] * 3, "boat": [BOX] * 3}


@pytest.mark.parametrize("category", sorted(PARTS))
def test_parts_counts_and_canonical_frame(category):
    meshes = procedural_instances(category, n=3, seed=0)
    parts = PARTS[category]
    assert [m.spec.name for m in meshes] == [f"procedural/{category}0{i}" for i in range(3)]
    for m in meshes:
        assert m.vertices.shape == (sum(v for v, _ in parts), 3) and m.faces.shape == (sum(f for _, f in parts), 3)
        lo, hi = m.vertices.min(0), m.vertices.max(0)
        assert np.allclose((lo + hi) / 2, 0.0, atol=1e-6) and (hi - lo).max() == pytest.approx(1.0)
        assert int(np.argmax(hi - lo)) == 1  # the length along y (front toward -y)
        assert m.spec.licence == "MIT (generated)" and m.texture.mode == "RGBA"
        # one texture column per part, opaque, and every part's vertices read their own part's column
        tex = np.asarray(m.texture)
        assert tex.shape == (4, 4 * len(parts), 4) and (tex[..., 3] == 255).all()
        start = 0
        for j, (nv, _) in enumerate(parts):
            assert np.allclose(m.uv[start : start + nv, 0], (4 * j + 2) / (4 * len(parts)))
            start += nv


def test_every_part_is_a_closed_surface():
    """Each edge of the car's triangles is shared by exactly two of them, once in each direction (a
    closed, consistently oriented surface), and each part is a sphere: V - E + F = 2."""
    m = procedural_instances("car", n=1)[0]
    edges = np.concatenate([m.faces[:, [0, 1]], m.faces[:, [1, 2]], m.faces[:, [2, 0]]])
    directed = {tuple(e) for e in edges.tolist()}
    assert len(directed) == len(edges) and all((b, a) in directed for a, b in directed)
    n_parts = len(PARTS["car"])
    assert len(m.vertices) - len(edges) // 2 + len(m.faces) == 2 * n_parts


def test_seeded_and_distinct():
    a, b = procedural_instances("car", n=2, seed=0), procedural_instances("car", n=2, seed=0)
    assert all(np.array_equal(x.vertices, y.vertices) for x, y in zip(a, b))
    assert not np.array_equal(a[0].vertices, a[1].vertices)  # instances differ
    assert not np.array_equal(a[0].vertices, procedural_instances("car", n=1, seed=1)[0].vertices)
    assert len(procedural_instances("boat")) == N_INSTANCES
    with pytest.raises(ValueError, match="category: no procedural model for 'bicycle'"):
        procedural_instances("bicycle", n=1)
