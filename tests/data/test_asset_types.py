"""The types of the 3D-model pipeline (nvsm.data.asset_types): the spec's cache key, a mesh's face
normals and vertex colours, and reading a texture that may be missing or broken."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image

from nvsm.data.asset_types import FRONT_MINUS_X, AssetSpec, TexturedMesh, open_rgba


def test_key_is_the_name_made_file_system_safe():
    spec = AssetSpec("aeroplane", "fgai/A320/Lufthansa Cargo", "fgfs-models-ai", Path("a.ac"), "GPL")
    assert spec.key == "fgai_A320_Lufthansa_Cargo"
    assert AssetSpec("car", "torcs/p406-v1.2", "p", Path("a.ac"), "GPL").key == "torcs_p406-v1.2"


def test_front_minus_x_turns_native_axes_into_canonical_ones():
    r = np.array(FRONT_MINUS_X, dtype=float)
    assert np.allclose(r @ r.T, np.eye(3)) and np.isclose(np.linalg.det(r), 1.0)
    assert np.allclose(r @ [0, 1, 0], [0, 0, 1])  # AC3D's y (up) is canonical z (up)


def textured(vertices, faces, uv, texture) -> TexturedMesh:
    spec = AssetSpec("car", "t", "p", Path("t.ac"), "GPL")
    return TexturedMesh(
        np.asarray(vertices, np.float32),
        np.asarray(faces),
        np.asarray(uv, np.float32),
        texture,
        spec,
        1.0,
        np.zeros(3, np.float32),
    )


def test_face_normals_are_unit_counter_clockwise_and_zero_when_degenerate():
    v = [[0, 0, 0], [2, 0, 0], [0, 3, 0], [0, 0, 5], [4, 0, 0]]
    m = textured(v, [[0, 1, 2], [0, 2, 1], [0, 3, 2], [0, 1, 4]], np.zeros((5, 2)), Image.new("RGBA", (1, 1)))
    np.testing.assert_allclose(m.face_normals, [[0, 0, 1], [0, 0, -1], [-1, 0, 0], [0, 0, 0]], atol=1e-7)
    assert m.face_normals.dtype == np.float32


def test_vertex_colours_are_the_nearest_texels_with_v_up():
    pixels = np.zeros((2, 2, 4), np.uint8)
    pixels[0, 0] = (255, 0, 0, 255)  # top left
    pixels[0, 1] = (0, 255, 0, 255)  # top right
    pixels[1, 0] = (0, 0, 255, 255)  # bottom left
    pixels[1, 1] = (9, 9, 9, 128)  # bottom right
    uv = [[0.1, 0.9], [0.9, 0.9], [0.1, 0.1], [0.9, 0.1], [1.0, 0.0]]  # (1, 0): clipped into the image
    m = textured(np.zeros((5, 3)), [[0, 1, 2]], uv, Image.fromarray(pixels, "RGBA"))
    np.testing.assert_array_equal(
        m.vertex_colours(), [pixels[0, 0], pixels[0, 1], pixels[1, 0], pixels[1, 1], pixels[1, 1]]
    )


def test_to_trimesh_keeps_vertices_faces_and_uv():
    m = textured(
        [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 1, 0]],
        [[0, 1, 2]],
        [[0, 0], [1, 0], [0, 1], [1, 1]],
        Image.new("RGBA", (4, 4), (10, 20, 30, 255)),
    )
    t = m.to_trimesh()
    assert len(t.vertices) == 4  # not merged: the duplicate vertex stays (process=False)
    np.testing.assert_array_equal(t.faces, [[0, 1, 2]])
    np.testing.assert_allclose(t.visual.uv, m.uv)


def test_open_rgba_missing_broken_and_good(tmp_path):
    assert open_rgba(tmp_path / "none.png") is None
    (tmp_path / "bad.png").write_bytes(b"not a png")
    assert open_rgba(tmp_path / "bad.png") is None
    Image.new("RGB", (3, 2), (1, 2, 3)).save(tmp_path / "good.png")
    img = open_rgba(tmp_path / "good.png")
    assert img.mode == "RGBA" and img.size == (3, 2) and img.getpixel((0, 0)) == (1, 2, 3, 255)
