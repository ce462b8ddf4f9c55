"""Lamps on rendered cars (nvsm.data.lamps, ``nvsm data synth --lamps``)."""

import dataclasses
import json

import numpy as np
import pytest
from PIL import Image

from nvsm.data.asset_types import TexturedMesh
from nvsm.data.format import Dataset
from nvsm.data.lamps import HEAD_RGB, STRIP, TAIL_RGB, add_lamps, first_hits
from nvsm.data.procedural import procedural_instances
from nvsm.data.synth import MeshRenderer, SynthConfig, build_synth


def _box():
    """A textured box spanning x -0.2..0.2, y -0.5..0.5, z -0.15..0.15, one grey texture."""
    inst = procedural_instances("car", n=1, seed=0)[0]
    x, y, z = 0.2, 0.5, 0.15
    v = np.array([[sx * x, sy * y, sz * z] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], np.float32)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    faces = np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))], np.int64)
    tex = Image.new("RGBA", (8, 8), (90, 90, 90, 255))
    tex.putpixel((0, 0), (0, 255, 0, 255))  # top-left texel: uv (0, 1)
    uv = np.tile([[0.5, 0.5]], (8, 1)).astype(np.float32)
    uv[0] = (0.0 + 1 / 16, 1.0 - 1 / 16)  # vertex 0 points at the green texel
    return TexturedMesh(
        vertices=v, faces=faces, uv=uv, texture=tex, spec=inst.spec, native_scale=1.0, native_center=np.zeros(3)
    )


def _texel(img: Image.Image, uv) -> tuple[int, ...]:
    w, h = img.size
    return img.getpixel((int(uv[0] * w), int((1 - uv[1]) * h)))[:3]


def test_first_hits_known_distances():
    m = _box()
    origins = np.array([[0.0, 1.0, 0.0], [0.1, 1.0, 0.05], [0.5, 1.0, 0.0]])
    d = first_hits(m.vertices, m.faces, origins, np.array([0.0, -1.0, 0.0]))
    assert d[0] == pytest.approx(0.5) and d[1] == pytest.approx(0.5) and np.isinf(d[2])  # the third misses


def test_add_lamps_places_two_pairs_on_the_ends_and_keeps_the_texture():
    m = _box()
    lm = add_lamps(m, seed=1)
    assert len(lm.vertices) == len(m.vertices) + 16 and len(lm.faces) == len(m.faces) + 8
    assert np.array_equal(lm.vertices[:8], m.vertices) and np.array_equal(lm.faces[: len(m.faces)], m.faces)
    assert lm.texture.size == (8, 8 + STRIP)
    # the original vertices still point at their texels
    assert _texel(lm.texture, lm.uv[0]) == (0, 255, 0) and _texel(lm.texture, lm.uv[1]) == (90, 90, 90)
    new, uvs = lm.vertices[8:], lm.uv[8:]
    rear, front = new[:8], new[8:]
    assert np.allclose(rear[:, 1], 0.504, atol=1e-6) and np.allclose(front[:, 1], -0.504, atol=1e-6)
    assert all(_texel(lm.texture, u) == TAIL_RGB for u in uvs[:8])
    assert all(_texel(lm.texture, u) == HEAD_RGB for u in uvs[8:])
    # tail lamps at 0.55 of the height, one each side of the centre line
    assert np.allclose(rear[:, 2].mean(), -0.15 + 0.55 * 0.3, atol=1e-6)
    assert (rear[:4, 0] < 0).all() and (rear[4:, 0] > 0).all()
    assert not np.array_equal(add_lamps(m, seed=2).vertices, lm.vertices)  # sizes vary by seed


def test_rendered_rear_shows_the_tail_lamps():
    """Seen from behind (azimuth pi), red appears; from the front (azimuth 0) it does not."""
    pytest.importorskip("moderngl")
    lm = add_lamps(_box(), seed=0)
    try:
        r = MeshRenderer((64, 160), 1)
    except Exception as e:  # no EGL here
        pytest.skip(f"no headless GL: {e}")
    red = {}
    for name, az in (("rear", np.pi), ("front", 0.0)):
        rgba = r.render(lm, (az, 0.1, 0.0, 5.0), 700.0, (80, 32), ambient=1.0)
        px = rgba[..., :3].astype(int)
        red[name] = int(((px[..., 0] > 150) & (px[..., 1] < 60) & (px[..., 2] < 60)).sum())
    r.ctx.release()
    assert red["rear"] > 10 and red["front"] == 0


def test_synth_lamps_option_changes_only_the_cars_appearance(tmp_path):
    pytest.importorskip("moderngl")
    base = SynthConfig(categories=("car",), n_train=3, n_test=1, occlusion_levels=(0,), scale=0.25, procedural=True)
    try:
        a = build_synth(tmp_path / "a", base, progress=False)
    except Exception as e:  # no EGL here
        pytest.skip(f"no headless GL: {e}")
    b = build_synth(tmp_path / "b", dataclasses.replace(base, lamps=True), progress=False)
    ga, gb = (json.loads((p / "dataset.json").read_text())["generator"] for p in (a, b))
    assert gb["config"]["lamps"] is True and ga["config"]["lamps"] is False
    assert ga["cuboid_ranges"] == gb["cuboid_ranges"]  # the cuboids come from the models without lamps
    ra, rb = (Dataset(p).split("car", "train") for p in (a, b))
    for x, y in zip(ra.records, rb.records):
        assert x.pose == y.pose and x.instance == y.instance
    diff = [not np.array_equal(np.asarray(ra.load_image(x)), np.asarray(rb.load_image(y))) for x, y in zip(ra, rb)]
    assert any(diff)
