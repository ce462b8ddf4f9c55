"""The files of a PASCAL3D+ release (nvsm.data.pascal3d_release): the category cuboid of hand-made
CAD models, polygon faces as fans, and records given as the plain values ``loadmat`` becomes. The
OFF reader's refusals and real ``.mat`` files (every ``loadmat`` variant) are in ``test_pascal3d.py``
beside the converter that uses them."""

from __future__ import annotations

import numpy as np
import pytest

from nvsm.data.format import DatasetError
from nvsm.data.pascal3d_release import VIEWPOINT_FIELDS, category_cuboid_ranges, load_off, parse_record


def box_off(lo, hi) -> str:
    corners = [(x, y, z) for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
    return "OFF\n# a box\n8 1 0\n" + "".join(f"{x} {y} {z}\n" for x, y, z in corners) + "4 0 1 3 2 255 0 0\n"


def test_a_polygon_is_a_fan_of_triangles_and_colours_are_ignored(tmp_path):
    (tmp_path / "q.off").write_text(box_off((0, 0, 0), (1, 2, 3)))
    v, f = load_off(tmp_path / "q.off")
    assert v.shape == (8, 3) and v[-1].tolist() == [1, 2, 3]
    assert f.tolist() == [[0, 1, 3], [0, 3, 2]]


def test_the_category_cuboid_spans_the_digit_named_models(tmp_path):
    (tmp_path / "01.off").write_text(box_off((-1, -2, 0), (1, 2, 1)))
    (tmp_path / "02.off").write_text(box_off((-0.5, -3, 0), (0.5, 1, 1.5)))
    (tmp_path / "big.off").write_text(box_off((-100, -100, -100), (100, 100, 100)))  # not NN.off: not read
    assert category_cuboid_ranges(tmp_path, coverage=1.0) == ((-1.0, 1.0), (-3.0, 2.0), (0.0, 1.5))
    with pytest.raises(DatasetError, match="CAD folder not found"):
        category_cuboid_ranges(tmp_path / "none")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match=r"no CAD models \(NN.off\)"):
        category_cuboid_ranges(tmp_path / "empty")
    (tmp_path / "03.off").write_text("OFF\n8 1 0\n")
    with pytest.raises(DatasetError, match="03.off: truncated"):
        category_cuboid_ranges(tmp_path)


def test_a_record_of_plain_values_becomes_objects():
    viewpoint = {
        "azimuth": 30,
        "elevation": 5.0,
        "theta": 0.0,
        "distance": 6.0,
        "focal": 1.0,
        "px": 250.0,
        "py": 180.0,
        "viewport": 3000.0,
    }
    record = {
        "imgsize": np.array([500.0, 375.0, 3.0]),
        "objects": [
            {
                "class": "car",
                "bbox": np.array([10, 20, 200, 150]),
                "cad_index": 3,
                "truncated": 1,
                "occluded": 0,
                "difficult": False,
                "viewpoint": viewpoint,
            },
            {"class": "person", "bbox": None, "cad_index": float("nan"), "viewpoint": None},
            {"class": "car", "viewpoint": {"azimuth": 10, "elevation": None}},
        ],
    }
    r = parse_record(record, "a.mat")
    assert (r.width, r.height, len(r.objects)) == (500, 375, 3)
    car, person, partial = r.objects
    assert (car.index, car.cls, car.bbox, car.cad_index) == (0, "car", (10.0, 20.0, 200.0, 150.0), 3)
    assert (car.truncated, car.occluded, car.difficult) == (True, False, False)
    assert car.viewpoint == {k: float(v) for k, v in viewpoint.items()}
    assert (person.index, person.bbox, person.cad_index, person.viewpoint) == (1, None, None, None)
    assert set(partial.viewpoint) == set(VIEWPOINT_FIELDS) and partial.viewpoint["azimuth"] == 10.0
    assert all(partial.viewpoint[k] is None for k in VIEWPOINT_FIELDS if k != "azimuth")
    one = parse_record([{"imgsize": [64, 48], "objects": {"class": "car", "viewpoint": None}}])
    assert len(one.objects) == 1 and one.objects[0].cls == "car" and one.width == 64


@pytest.mark.parametrize(
    ("record", "match"),
    [
        ([1, 2], "'record' is not a struct"),
        ({"objects": []}, "imgsize missing"),
        ({"imgsize": [64, 48]}, "record.objects missing"),
        ({"imgsize": [64, 48], "objects": [3]}, r"objects\(1\) is not a struct"),
        ({"imgsize": [64, 48], "objects": [{"class": "car"}]}, r"objects\(1\) has no viewpoint field"),
        ({"imgsize": [64, 48], "objects": [{"viewpoint": 5}]}, r"objects\(1\).viewpoint is not a struct"),
        ({"imgsize": [64, 48], "objects": [{"viewpoint": None, "bbox": [1, 2, 3]}]}, "bbox needs 4 values, got 3"),
    ],
)
def test_a_malformed_record_is_refused_naming_the_file(record, match):
    with pytest.raises(DatasetError, match=match) as info:
        parse_record(record, "x/a.mat")
    assert str(info.value).startswith("x/a.mat: ")
