"""The photo index of ``nvsm data photos`` (nvsm.data.photo_index): a line to an entry with its
angles in radians (azimuth in [0, 2 pi), theta in (-pi, pi]), each bad field named with its line,
repeated files, and the ``skip`` policy."""

from __future__ import annotations

import json
import math

import pytest

from nvsm.data.format import DatasetError, ErrorPolicy
from nvsm.data.photo_index import PhotoEntry, parse_index_line, read_index


def test_a_line_becomes_an_entry_with_radians_and_defaults():
    line = {
        "file": "cars/a.jpg",
        "bbox": [1, 2, 30, 40],
        "azimuth_deg": -90,
        "elevation_deg": 10,
        "theta_deg": 270,
        "source_url": "u",
    }
    e = parse_index_line(json.dumps(line), 3, "index.jsonl:3")
    assert (e.line, e.file, e.bbox, e.viewpoint, e.dataset, e.id, e.width, e.height) == (
        3,
        "cars/a.jpg",
        (1.0, 2.0, 30.0, 40.0),
        None,
        "photos",
        "a",
        None,
        None,
    )
    assert e.pose == pytest.approx((1.5 * math.pi, math.radians(10), -0.5 * math.pi))
    assert e.rest == {"source_url": "u"} and e.label == "pose"
    vp = parse_index_line('{"file": "b.png", "viewpoint": "rear", "id": "b7", "width": 64, "height": 48}', 1, "x")
    assert (vp.label, vp.viewpoint, vp.pose, vp.id, vp.width, vp.height) == ("viewpoint", "rear", None, "b7", 64, 48)
    assert parse_index_line('{"file": "c.png", "bbox": null}', 1, "x").label == "none"


@pytest.mark.parametrize(
    ("line", "match"),
    [
        ("[1]", "x: "),
        ('{"file": ""}', "needs 'file'"),
        ('{"file": "../a.png"}', "must be a relative path inside the root"),
        ('{"file": "/a.png"}', "must be a relative path inside the root"),
        ('{"file": "a.png", "bbox": [0, 0, 10]}', "bbox must be null or 4 finite numbers"),
        ('{"file": "a.png", "bbox": [5, 0, 5, 10]}', "is empty"),
        ('{"file": "a.png", "viewpoint": "up"}', "viewpoint 'up' is not one of"),
        ('{"file": "a.png", "azimuth_deg": 10}', "a pose needs all of"),
        ('{"file": "a.png", "azimuth_deg": 1, "elevation_deg": 2, "theta_deg": 3, "viewpoint": "rear"}', "not both"),
        ('{"file": "a.png", "dataset": ""}', "dataset must be a non-empty string"),
        ('{"file": "a.png", "width": true}', "width must be a positive integer"),
        ('{"file": "a.png", "height": 0}', "height must be a positive integer"),
        ('{"file": "a.png", "id": "a/b"}', "id must be a non-empty string without '/'"),
    ],
)
def test_a_bad_field_is_named(line, match):
    with pytest.raises(DatasetError, match=match) as info:
        parse_index_line(line, 1, "x")
    assert str(info.value).startswith("x: ")


def test_read_index_skips_blank_lines_and_refuses_repeats(tmp_path):
    path = tmp_path / "index.jsonl"
    path.write_text('{"file": "a.png"}\n\n{"file": "b.png"}\n{"file": "a.png"}\n{"file": "../c.png"}\n')
    with pytest.raises(DatasetError, match=rf"{path}:4: file 'a.png' repeats line 1"):
        read_index(path)
    policy = ErrorPolicy("skip")
    got = read_index(path, policy)
    assert [(e.file, e.line) for e in got] == [("a.png", 1), ("b.png", 3)]
    assert len(policy.skipped) == 2 and policy.skipped[1].startswith(f"{path}:5: ")
    assert all(isinstance(e, PhotoEntry) for e in got)
    with pytest.raises(DatasetError, match="photo index not found"):
        read_index(tmp_path / "missing.jsonl")
