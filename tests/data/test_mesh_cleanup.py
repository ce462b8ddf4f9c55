"""Geometry clean-up of the 3D models (nvsm.data.mesh_cleanup): a wake sheet below a hull goes, a
deck inside its footprint stays; a small part floating away goes, a large one stays; the four TORCS
wheels land where a hand-made ``<car>.xml`` puts them."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from nvsm.data.asset_types import FRONT_MINUS_X, AssetSpec, Part
from nvsm.data.mesh_cleanup import remove_detached, remove_water_sheets, torcs_wheels


def box(lo, hi, label: str, faces: int = 12) -> Part:
    """An axis-aligned box's 8 corners with ``faces`` triangles (their indices do not matter here)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    return Part(corners, np.zeros((faces, 3), np.int64), None, None, None, (1.0, 1.0, 1.0), label)


SPEC = AssetSpec("boat", "test/boat", "pkg", Path("boat.ac"), "GPL")


def labels(parts: list[Part]) -> list[str]:
    return [p.label for p in parts]


def test_a_wake_reaching_beyond_the_hull_is_removed_a_deck_is_not():
    hull = box((0, 0, 0), (10, 3, 3), "hull")
    wake = box((-5, -4, 0), (20, 7, 0.01), "wake")  # flat, at the bottom, reaches far beyond the hull
    bottom = box((1, 0.5, 0), (9, 2.5, 0.01), "flat bottom")  # flat and low, inside the hull's footprint
    mast = box((4, 1, 3), (4.2, 1.2, 8), "mast")
    assert labels(remove_water_sheets([hull, wake, bottom, mast], SPEC)) == ["hull", "flat bottom", "mast"]
    high = box((-5, -4, 2.9), (20, 7, 2.91), "awning")  # flat and wide but not at the bottom
    assert labels(remove_water_sheets([hull, high], SPEC)) == ["hull", "awning"]
    assert labels(remove_water_sheets([wake], SPEC)) == ["wake"]  # one part: nothing to compare with


def test_small_parts_floating_away_are_removed_large_or_touching_ones_kept(caplog):
    body = box((0, 0, 0), (4, 2, 1.5), "body", faces=1000)
    mirror = box((4.1, 0.5, 1), (4.3, 0.7, 1.2), "mirror", faces=10)  # within the gap: grouped with the body
    net = box((8, 8, 0), (9, 9, 1), "net", faces=20)  # far away, 2% of the faces
    trailer = box((-9, 0, 0), (-5, 2, 1.5), "trailer", faces=900)  # far away, but large
    with caplog.at_level(logging.INFO, logger="nvsm.data.mesh_cleanup"):
        kept = remove_detached([body, mirror, net, trailer], SPEC)
    assert labels(kept) == ["body", "mirror", "trailer"]
    assert "removed detached part 'net' (20 faces)" in caplog.text


TORCS_XML = """<?xml version="1.0"?>
<params name="car">
  <section name="Front Axle"><attnum name="xpos" unit="m" val="1.2"/></section>
  <section name="Rear Axle"><attnum name="xpos" unit="m" val="-1.3"/></section>
  {wheels}
</params>
"""
WHEEL = """<section name="{name}">
    <attnum name="ypos" unit="m" val="{y}"/>
    <attnum name="rim diameter" unit="in" val="15"/>
    <attnum name="tire width" unit="mm" val="200"/>
    <attnum name="tire height-width ratio" val="0.5"/>
    <attnum name="ride height" unit="mm" val="100"/>
  </section>"""
SIDES = {"Front Right Wheel": -0.8, "Front Left Wheel": 0.8, "Rear Right Wheel": -0.75, "Rear Left Wheel": 0.75}


def torcs_spec(tmp_path: Path, wheels: dict[str, float]) -> AssetSpec:
    xml = tmp_path / "car.xml"
    body = "\n".join(WHEEL.format(name=n, y=y) for n, y in wheels.items())
    xml.write_text(TORCS_XML.format(wheels=body))
    return AssetSpec("car", "torcs/test", "pkg", tmp_path / "car.ac", "GPL", wheels_xml=xml)


def test_torcs_wheels_stand_on_the_floor_at_the_axles(tmp_path):
    floor = box((-1, -2, 0.25), (1, 2, 1.4), "body")  # canonical axes, its floor at z 0.25
    parts = torcs_wheels(torcs_spec(tmp_path, SIDES), [floor], np.array(FRONT_MINUS_X, float))
    assert len(parts) == 8  # a tread and the two sides of each wheel
    radius = 15 * 0.0254 / 2 + 0.2 * 0.5  # rim radius + the tyre's height
    # TORCS (x forward, y left, z up) -> canonical (-y, x, z); the wheel stands ride height below the floor
    expected = {
        "Front Right Wheel": (0.8, 1.2),
        "Front Left Wheel": (-0.8, 1.2),
        "Rear Right Wheel": (0.75, -1.3),
        "Rear Left Wheel": (-0.75, -1.3),
    }
    for tread, sides in zip(parts[::2], parts[1::2]):
        x, y = expected[tread.label.removeprefix("wheel ")]
        np.testing.assert_allclose(tread.vertices.mean(0), [x, y, 0.25 - 0.1 + radius], atol=1e-9)
        np.testing.assert_allclose(np.ptp(tread.vertices, 0), [0.2, 2 * radius, 2 * radius], rtol=0.02)
        assert tread.colour == (0.06, 0.06, 0.06)
        assert sides.uv is None and sides.colour == (0.45, 0.45, 0.45)  # no tex-wheel.rgb beside the model
        assert len(tread.faces) == 48 and len(sides.faces) == 48  # 24 segments


def test_an_incomplete_wheel_is_skipped_and_a_broken_file_gives_none(tmp_path, caplog):
    spec = torcs_spec(tmp_path, {k: v for k, v in SIDES.items() if k != "Rear Left Wheel"})
    floor = [box((-1, -2, 0), (1, 2, 1), "body")]
    with caplog.at_level(logging.WARNING, logger="nvsm.data.mesh_cleanup"):
        assert len(torcs_wheels(spec, floor, np.eye(3))) == 6
    assert "'Rear Left Wheel' incomplete" in caplog.text
    spec.wheels_xml.write_text("<params><section")
    assert torcs_wheels(spec, floor, np.eye(3)) == []
