"""The Debian-asset pipeline on a tiny hand-made AC3D car (needs Debian's `assimp` command)."""

import shutil

import numpy as np
import pytest
from PIL import Image

from nvsm.data import assets as A

pytestmark = pytest.mark.skipif(shutil.which("assimp") is None, reason="Debian's assimp-utils is not installed")


def box(x0, x1, y0, y1, z0, z1):
    v = [(x, y, z) for x in (x0, x1) for y in (y0, y1) for z in (z0, z1)]
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    tris = [t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))]
    return v, tris


def write_ac(path, parts):
    lines = [
        "AC3Db",
        'MATERIAL "m" rgb 1 1 1 amb 1 1 1 emis 0 0 0 spec 0 0 0 shi 10 trans 0',
        "OBJECT world",
        f"kids {len(parts)}",
    ]
    for name, (verts, tris) in parts:
        lines += ["OBJECT poly", f'name "{name}"', 'texture "mini.png"', f"numvert {len(verts)}"]
        lines += [f"{x} {y} {z}" for x, y, z in verts]
        lines.append(f"numsurf {len(tris)}")
        for t in tris:
            lines += ["SURF 0x10", "mat 0", "refs 3"] + [f"{i} 0.5 0.5" for i in t]
        lines.append("kids 0")
    path.write_text("\n".join(lines) + "\n")


@pytest.fixture
def mini_torcs(tmp_path):
    car = tmp_path / "torcs" / "cars" / "mini"
    car.mkdir(parents=True)
    # AC3D frame of TORCS: x forward, y up, z = -left. Body 4 m long, 1.8 m wide, 1.2 m tall,
    # plus a "bonnet ornament" at the front (+x) on top.
    body = box(-2.0, 2.0, 0.3, 1.5, -0.9, 0.9)
    nose = box(1.7, 2.0, 1.5, 1.8, -0.1, 0.1)
    write_ac(car / "mini.acc", [("body", body), ("nose", nose)])
    Image.new("RGB", (8, 8), (200, 30, 30)).save(car / "mini.png")
    return tmp_path / "torcs"


def test_tiny_car_is_normalised_into_the_pascal_frame(mini_torcs, tmp_path):
    specs = A.list_instances("car", torcs_dir=mini_torcs)
    assert [s.name for s in specs] == ["torcs/mini"]
    mesh = A.load_instance(specs[0], cache_dir=tmp_path / "cache")
    v = mesh.vertices
    lo, hi = v.min(0), v.max(0)
    assert np.allclose((lo + hi) / 2, 0, atol=1e-5)  # centred
    assert np.isclose((hi - lo).max(), 1.0, atol=1e-5)  # longest extent 1
    ext = hi - lo
    assert ext[1] == pytest.approx(1.0, abs=1e-4)  # the length lies along y
    assert ext[0] == pytest.approx(1.8 / 4.0, abs=1e-3)  # width along x
    assert ext[2] == pytest.approx(1.5 / 4.0, abs=1e-3)  # height along z (up)
    # the front (the ornament, the highest part) is at -y
    top = v[v[:, 2] > hi[2] - 1e-4]
    assert top[:, 1].mean() < -0.3
    assert mesh.native_scale == pytest.approx(4.0, abs=1e-3)
    assert mesh.faces.shape[1] == 3 and mesh.uv.shape == (len(v), 2)
    # cached: the second load reads the cache and gives the same mesh
    again = A.load_instance(specs[0], cache_dir=tmp_path / "cache")
    assert np.allclose(again.vertices, v)


def test_broken_model_names_the_file(mini_torcs, tmp_path):
    bad = mini_torcs / "cars" / "mini" / "mini.acc"
    bad.write_text("this is not AC3D\n")
    spec = A.list_instances("car", torcs_dir=mini_torcs)[0]
    with pytest.raises(A.AssetError, match="mini"):
        A.load_instance(spec, cache_dir=tmp_path / "cache2")
