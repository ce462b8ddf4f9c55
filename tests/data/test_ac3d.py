"""AC3D -> OBJ (nvsm.data.ac3d) on a hand-made three-object AC3D file: one material per (object,
material, texture), ``texrep`` baked into the UVs, the texture found by another name and format,
the dropped objects, the refusals; then, with Debian's ``assimp``, the parts it loads."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from nvsm.data import ac3d
from nvsm.data.ac3d import convert_ac3d, load_parts
from nvsm.data.asset_types import AssetError, AssetSpec

RED = 'MATERIAL "red" rgb 1 0 0  amb 0.2 0.2 0.2  emis 0 0 0  spec 0 0 0  shi 0  trans 0'
GLASS = 'MATERIAL "glass" rgb 0.5 0.5 0.5  amb 0.2 0.2 0.2  emis 0 0 0  spec 0 0 0  shi 0  trans 0.95'
SURF = "SURF 0x10\nmat {mat}\nrefs 3\n{refs}"
BODY_SURFS = (
    SURF.format(mat=0, refs="0 0 0\n1 0.5 0\n2 0.5 1") + "\n" + SURF.format(mat=0, refs="0 0 0\n2 0.5 1\n3 0 1")
)
BODY = f"""OBJECT poly
name "body"
texture "tex/Paint.rgb"
texture "tex/Paint.rgb"
texrep 2 1
numvert 4
0 0 0
1 0 0
1 1 0
0 1 0
numsurf 2
{BODY_SURFS}
kids 0"""
TRIANGLE = """OBJECT poly
name "{name}"
numvert 3
0 0 {z}
1 0 {z}
0 1 {z}
numsurf 1
{surf}
kids 0"""
WINDOW = TRIANGLE.format(name="window", z=1, surf=SURF.format(mat=1, refs="0 0 0\n1 0 0\n2 0 0"))
WAKE = TRIANGLE.format(name="wake", z=2, surf=SURF.format(mat=0, refs="0 0 0\n1 0 0\n2 0 0"))


def write_model(folder: Path, *objects: str, materials: tuple[str, ...] = (RED, GLASS)) -> AssetSpec:
    """``folder/model.ac`` with ``objects`` under the world, and the body's texture saved as
    ``paint.png`` (the file names ``tex/Paint.rgb``: found by its stem in the model's folder)."""
    folder.mkdir(parents=True, exist_ok=True)
    body = "\n".join(["AC3Db", *materials, "OBJECT world", f"kids {len(objects)}", *objects])
    (folder / "model.ac").write_text(body + "\n", encoding="latin-1")
    Image.new("RGB", (4, 4), (0, 255, 0)).save(folder / "paint.png")
    (folder / "work").mkdir()
    return AssetSpec("boat", "test/model", "pkg", folder / "model.ac", "GPL", drop_objects="^wake$")


def fake_assimp(calls: list):
    """A stand-in for ``assimp export``: records the call and writes an empty ``model.obj``."""

    def run(cmd, cwd, **kwargs):
        calls.append(cmd)
        (Path(cwd) / "model.obj").write_text("")
        return subprocess.CompletedProcess(cmd, 0, "", "")

    return run


def test_each_object_gets_its_material_uvs_are_repeated_and_the_texture_found(tmp_path, monkeypatch):
    calls: list = []
    monkeypatch.setattr(ac3d.subprocess, "run", fake_assimp(calls))
    spec = write_model(tmp_path, BODY, WINDOW, WAKE)
    work = tmp_path / "work"
    timings: dict = {}
    table = convert_ac3d(spec, work, refresh=False, timings=timings)
    assert calls == [["assimp", "export", "model.ac", "model.obj"]] and "assimp" in timings
    got = [(m.name, m.object, m.colour, m.transparency, m.texture, m.dropped, m.ac_material) for m in table]
    assert got == [
        ("p0000", "body", (1.0, 0.0, 0.0), 0.0, "tex000_paint.png", False, 0),
        ("p0001", "window", (0.5, 0.5, 0.5), 0.95, None, False, 1),
        ("p0002", "wake", (1.0, 0.0, 0.0), 0.0, None, True, 0),  # red again, but an object of its own
    ]
    assert table[0].texture_source == "tex/Paint.rgb"
    with Image.open(work / "tex000_paint.png") as image:
        assert image.mode == "RGBA" and image.getpixel((0, 0)) == (0, 255, 0, 255)
    rewritten = (work / "model.ac").read_text().splitlines()
    assert rewritten[1:4] == [
        RED.replace('"red"', '"p0000"'),
        GLASS.replace('"glass"', '"p0001"'),
        RED.replace('"red"', '"p0002"'),
    ]
    assert rewritten.count('texture "tex000_paint.png"') == 1 and not any(r.startswith("texrep") for r in rewritten)
    starts = [i + 1 for i, r in enumerate(rewritten) if r == "refs 3"]
    body_refs = [rewritten[i : i + 3] for i in starts[:2]]
    assert body_refs == [["0 0 0", "1 1 0", "2 1 1"], ["0 0 0", "2 1 1", "3 0 1"]]  # u 0.5 repeated twice: 1
    assert rewritten[starts[2] : starts[2] + 3] == ["0 0 0", "1 0 0", "2 0 0"]  # the window: no texrep
    assert [r for r in rewritten if r.startswith("mat ")] == ["mat 0", "mat 0", "mat 1", "mat 2"]
    # up to date: read from materials.json, assimp not run again; refresh runs it
    again: dict = {}
    assert [m.name for m in convert_ac3d(spec, work, refresh=False, timings=again)] == ["p0000", "p0001", "p0002"]
    assert again == {"convert": 0.0} and len(calls) == 1
    assert json.loads((work / "materials.json").read_text())["materials"][2]["dropped"] is True
    convert_ac3d(spec, work, refresh=True, timings={})
    assert len(calls) == 2


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("OBJ\n", "not an AC3D file"),
        ('AC3Db\nMAT "x"\nENDMAT\n', "MAT ... ENDMAT"),
        (f"AC3Db\n{RED}\n{WINDOW}\n", "object 'window' uses material 1 of 1"),
        ("AC3Db\nMATERIAL red rgb 1 0 0\n", "cannot parse"),
        ("AC3Db\nOBJECT poly\nnumvert x\n", "cannot parse line 3"),
    ],
)
def test_bad_files_are_refused_naming_the_file(tmp_path, monkeypatch, text, match):
    monkeypatch.setattr(ac3d.subprocess, "run", fake_assimp([]))
    (tmp_path / "model.ac").write_text(text)
    spec = AssetSpec("car", "bad", "pkg", tmp_path / "model.ac", "GPL")
    with pytest.raises(AssetError, match=match) as info:
        convert_ac3d(spec, tmp_path, refresh=False, timings={})
    assert str(tmp_path / "model.ac") in str(info.value)


def test_a_missing_converter_says_what_to_install(tmp_path, monkeypatch):
    def missing(*args, **kwargs):
        raise FileNotFoundError("assimp")

    monkeypatch.setattr(ac3d.subprocess, "run", missing)
    spec = write_model(tmp_path, WINDOW)
    with pytest.raises(AssetError, match="apt-get install assimp-utils"):
        convert_ac3d(spec, tmp_path / "work", refresh=False, timings={})


@pytest.mark.skipif(shutil.which("assimp") is None, reason="Debian's assimp-utils is not installed")
def test_assimp_converts_and_only_the_kept_parts_load(tmp_path):
    spec = write_model(tmp_path, BODY, WINDOW, WAKE)
    work = tmp_path / "work"
    parts = load_parts(work, convert_ac3d(spec, work, refresh=False, timings={}), spec)
    assert [p.label for p in parts] == ["body"]  # the window is see-through (0.95), the wake dropped by name
    body = parts[0]
    np.testing.assert_allclose(body.vertices, [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
    np.testing.assert_array_equal(body.faces, [[0, 1, 2], [0, 2, 3]])
    np.testing.assert_allclose(body.uv, [[0, 0], [1, 0], [1, 1], [0, 1]])  # texrep 2: u 0.5 -> 1
    assert body.colour == (1.0, 0.0, 0.0) and body.image_key == "tex000_paint.png"
    assert body.image.getpixel((0, 0)) == (0, 255, 0, 255)
