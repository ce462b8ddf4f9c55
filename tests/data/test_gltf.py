"""glTF/GLB car models (nvsm.data.gltf), the pieces under :func:`gltf_parts` (whose frame decisions
on whole cars are tested in ``test_car_models.py`` beside the car-model sources): the parts of a
hand-made scene with its node transforms, colours and glass, a material's paint, the frame's rows
and the placing of extra wheel meshes."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image

from nvsm.data.asset_types import AssetError
from nvsm.data.gltf import PAINT, GltfSpec, frame_rows, material_paint, scene_parts, wheel_parts


def box(extents, material: str, colour=(255, 255, 255, 255), alpha_mode=None, image=None) -> trimesh.Trimesh:
    mesh = trimesh.creation.box(extents=extents)
    mat = trimesh.visual.material.PBRMaterial(
        name=material, baseColorFactor=colour, alphaMode=alpha_mode, baseColorTexture=image
    )
    uv = (mesh.vertices[:, :2] > 0).astype(float) if image is not None else None
    mesh.visual = trimesh.visual.TextureVisuals(uv=uv, material=mat)
    return mesh


def glb(path: Path, nodes: dict[str, tuple[trimesh.Trimesh, tuple[float, float, float]]]) -> Path:
    """A GLB with one node per ``name: (mesh, translation)`` (the translation in the node's transform)."""
    scene = trimesh.Scene()
    for name, (mesh, shift) in nodes.items():
        scene.add_geometry(
            mesh, node_name=name, geom_name=name, transform=trimesh.transformations.translation_matrix(shift)
        )
    path.write_bytes(scene.export(file_type="glb"))
    return path


def by_label(parts) -> dict:
    return {p.label: p for p in parts}


def test_scene_parts_apply_node_transforms_and_read_colours(tmp_path):
    path = glb(
        tmp_path / "car.glb",
        {
            "body": (box((4, 1, 2), "carpaint", (255, 0, 0, 255)), (0, 0.5, 0)),
            "window": (box((1, 0.5, 0.1), "glass", (255, 255, 255, 51), alpha_mode="BLEND"), (0, 1.2, 0.5)),
        },
    )
    parts = by_label(scene_parts(path))
    assert set(parts) == {"body|carpaint", "window|glass"}
    body, window = parts["body|carpaint"], parts["window|glass"]
    np.testing.assert_allclose(body.vertices.min(0), [-2, 0, -1], atol=1e-6)  # the box moved up by its node
    np.testing.assert_allclose(body.vertices.max(0), [2, 1, 1], atol=1e-6)
    assert len(body.faces) == 12 and body.uv is None and body.image is None
    np.testing.assert_allclose(body.colour, (1.0, 0.0, 0.0))
    # glass at alpha 0.2 over the dark interior (0.08, 0.09, 0.10): opaque
    np.testing.assert_allclose(window.colour, 0.2 * 1.0 + 0.8 * np.array([0.08, 0.09, 0.10]), atol=1e-2)


def test_a_textured_part_keeps_its_image_and_paint_by_material_replaces_it(tmp_path):
    image = Image.new("RGBA", (8, 8), (0, 0, 255, 255))
    path = glb(tmp_path / "t.glb", {"body": (box((4, 1, 2), "Blue_Paint", image=image), (0, 0, 0))})
    (part,) = scene_parts(path)
    assert part.uv is not None and part.uv.shape == (len(part.vertices), 2)
    assert part.image.getpixel((0, 0)) == (0, 0, 255, 255) and part.image_key is not None
    (painted,) = scene_parts(path, paint_by_material=True)
    assert painted.image is None and painted.uv is None and painted.colour == material_paint("Blue_Paint")


def test_a_file_that_is_not_a_model_is_refused(tmp_path):
    (tmp_path / "x.glb").write_bytes(b"glTF but not really")
    with pytest.raises(AssetError, match="x.glb"):
        scene_parts(tmp_path / "x.glb")


def test_material_paint_takes_the_first_matching_word(caplog):
    assert material_paint("Window_Glass") == (0.10, 0.12, 0.14)
    assert material_paint("Plastic_Red") == (0.80, 0.06, 0.07)  # a red lamp, not red paint
    assert material_paint("paint_red") == (0.62, 0.07, 0.08)
    assert material_paint("TIRE") == material_paint("Rubber_Black") == (0.06, 0.06, 0.06)
    with caplog.at_level(logging.INFO, logger="nvsm.data.gltf"):
        assert material_paint("material_2") == (0.5, 0.5, 0.5)
    assert "'material_2' names no colour" in caplog.text
    assert all(0 <= c <= 1 for _, colour in PAINT for c in colour)


def test_frame_rows_are_left_minus_front_up_and_a_proper_rotation():
    # glTF: +y up, front -z -> canonical front -y (azimuth 0 looks at it), up +z, left = up x front
    rows = frame_rows(np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, -1.0]))
    np.testing.assert_allclose(rows, [[-1, 0, 0], [0, 0, 1], [0, 1, 0]])
    assert np.isclose(np.linalg.det(rows), 1.0)
    # a front that leans up is made horizontal first; the up axis need not be unit
    tilted = frame_rows(np.array([0.0, 0.0, 2.0]), np.array([1.0, 0.0, 0.5]))
    np.testing.assert_allclose(tilted, [[0, 1, 0], [-1, 0, 0], [0, 0, 1]], atol=1e-12)


def test_wheel_meshes_are_scaled_and_stand_on_their_anchors(tmp_path):
    tyre = glb(tmp_path / "tyre.glb", {"tyre": (box((0.25, 0.6, 0.6), "rubber"), (0.3, 0.3, 0.0))})
    spec = GltfSpec(
        category="car",
        name="test/car",
        package="test",
        path=tmp_path / "car.glb",
        licence="CC0",
        wheels=((str(tyre), (0.8, 0.0, 1.3), 1.0, "wheel front"), (str(tyre), (-0.8, 0.1, -1.3), -2.0, "wheel back")),
    )
    front, back = wheel_parts(spec)
    assert (front.label, back.label) == ("wheel front|rubber", "wheel back|rubber")
    # centred on the anchor across and along (x, z), its bottom at the anchor's height (y, glTF's up)
    np.testing.assert_allclose(front.vertices.min(0), [0.675, 0.0, 1.0], atol=1e-6)
    np.testing.assert_allclose(front.vertices.max(0), [0.925, 0.6, 1.6], atol=1e-6)
    np.testing.assert_allclose(back.vertices.min(0), [-1.05, 0.1, -1.9], atol=1e-6)  # twice the size
    np.testing.assert_allclose(back.vertices.max(0), [-0.55, 1.3, -0.7], atol=1e-6)
