"""The cache of converted meshes (nvsm.data.asset_cache): a hit gives back what was written, a
change of settings, a missing or damaged file is a miss; the stamps that key it."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from nvsm.data.asset_cache import file_stamp, read_cached_mesh, spec_json, write_cached_mesh
from nvsm.data.asset_types import AssetSpec, TexturedMesh

SPEC = AssetSpec("car", "torcs/p406", "torcs-data-cars", Path("/models/p406.ac"), "GPL-2+", (Path("/tex"),))
SETTINGS = {"version": 2, "max_texture_size": 64}


def mesh() -> TexturedMesh:
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float32)
    faces = np.array([[0, 1, 2], [0, 1, 3]], np.int64)
    uv = np.array([[0, 0], [1, 0], [0, 1], [1, 1]], np.float32)
    texture = Image.fromarray(np.arange(2 * 3 * 4, dtype=np.uint8).reshape(2, 3, 4), "RGBA")
    return TexturedMesh(vertices, faces, uv, texture, SPEC, 4.5, np.array([0.1, 0.2, 0.3], np.float32))


def test_a_written_mesh_reads_back_the_same(tmp_path):
    written = mesh()
    write_cached_mesh(tmp_path, written, SETTINGS)
    got = read_cached_mesh(tmp_path, SPEC, dict(SETTINGS))
    assert got is not None and got.spec is SPEC and got.timings == {}
    np.testing.assert_array_equal(got.vertices, written.vertices)
    np.testing.assert_array_equal(got.faces, written.faces)
    np.testing.assert_array_equal(got.uv, written.uv)
    np.testing.assert_array_equal(np.asarray(got.texture), np.asarray(written.texture))
    assert got.native_scale == 4.5
    np.testing.assert_array_equal(got.native_center, written.native_center)


def test_other_settings_or_a_missing_file_is_a_miss(tmp_path):
    write_cached_mesh(tmp_path, mesh(), SETTINGS)
    assert read_cached_mesh(tmp_path, SPEC, {**SETTINGS, "max_texture_size": 128}) is None
    assert read_cached_mesh(tmp_path / "nothing", SPEC, SETTINGS) is None
    (tmp_path / "atlas.png").unlink()
    assert read_cached_mesh(tmp_path, SPEC, SETTINGS) is None


@pytest.mark.parametrize("damaged", ["mesh.json", "mesh.npz", "atlas.png"])
def test_a_damaged_file_is_a_miss_not_an_error(tmp_path, damaged):
    write_cached_mesh(tmp_path, mesh(), SETTINGS)
    (tmp_path / damaged).write_bytes(b"\x00 not what it should be")
    assert read_cached_mesh(tmp_path, SPEC, SETTINGS) is None


def test_file_stamp_changes_with_size_and_time(tmp_path):
    f = tmp_path / "model.ac"
    f.write_text("AC3Db\n")
    os.utime(f, (1_000_000, 1_000_000))
    assert file_stamp(f) == [str(f), 6, 1_000_000]
    os.utime(f, (2_000_000, 2_000_000))
    assert file_stamp(f)[2] == 2_000_000
    f.write_text("AC3Db\nOBJECT world\n")
    assert file_stamp(f)[1] == 19


def test_spec_json_is_plain_json_of_every_field():
    j = spec_json(SPEC)
    assert j["path"] == "/models/p406.ac" and j["texture_dirs"] == ["/tex"]
    assert j["native_to_canonical"] == [[0, 0, 1], [1, 0, 0], [0, 1, 0]]
    assert j["wheels_xml"] is None and j["remove_water_sheets"] is False
    assert set(j) == set(SPEC.__dataclass_fields__)
