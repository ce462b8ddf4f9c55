"""The dataset format's vocabulary (nvsm.data.records): safe names and paths (a record cannot
reach outside its folder, by ``..``, an absolute path or a symbolic link), a record's pose and JSON
form, and its field checks. Crop sizes, the error policy and the record refusals of a whole
dataset are in ``test_format.py`` beside the reader and writer."""

from __future__ import annotations

import json
import os
from dataclasses import asdict

import pytest

from nvsm.data.records import Annotation, DatasetError, check_name, check_relative


def record(**kw) -> Annotation:
    base = dict(
        id="r01",
        image="images/r01.png",
        category="car",
        azimuth=0.5,
        elevation=0.2,
        theta=-0.05,
        distance=5.0,
        focal=750.0,
        principal=[21.0, 8.0],
        bbox=[2.0, 1.0, 40.0, 15.5],
        height=16,
        width=42,
        instance="inst0",
        source="synthetic",
    )
    return Annotation(**{**base, **kw})


@pytest.mark.parametrize("name", ["", ".", "..", "a/b", "a\\b", "a\0b", 3, None])
def test_check_name_refuses_what_could_leave_the_folder(name):
    with pytest.raises(DatasetError, match=r"^here: record id .* is not a plain name"):
        check_name(name, "record id", "here")


def test_check_name_keeps_plain_names():
    assert check_name("car_001.v2", "record id", "here") == "car_001.v2"


def test_check_relative_keeps_paths_inside_and_refuses_the_others(tmp_path):
    (tmp_path / "images").mkdir()
    assert check_relative(tmp_path, "images/a.png", "image", "f:1") == tmp_path / "images" / "a.png"
    assert check_relative(tmp_path, "images/../b.png", "image", "f:1") == tmp_path / "images" / ".." / "b.png"
    for rel, message in [
        ("../a.png", "resolves outside its split folder"),
        ("/etc/passwd", "is an absolute path"),
        ("C:/x.png", "is an absolute path"),
        ("\\x.png", "is an absolute path"),
        ("", "must be a path relative to"),
        (None, "must be a path relative to"),
    ]:
        with pytest.raises(DatasetError, match=rf"^f:1: image .*{message}"):
            check_relative(tmp_path, rel, "image", "f:1")
    os.symlink(tmp_path.parent, tmp_path / "images" / "up")
    with pytest.raises(DatasetError, match="resolves outside"):
        check_relative(tmp_path, "images/up/x.png", "image", "f:1")


def test_a_pose_record_writes_as_version_1_and_a_viewpoint_record_carries_no_pose():
    pose = record()
    assert pose.has_pose and pose.pose == [0.5, 0.2, -0.05, 5.0]
    d = json.loads(pose.to_json())
    assert "label" not in d and "viewpoint" not in d  # a version-1 record, byte for byte
    assert Annotation.from_dict(d) == pose
    view = record(azimuth=None, elevation=None, theta=None, label="viewpoint", viewpoint="rear")
    view.validate("v")
    assert not view.has_pose
    assert (
        json.loads(view.to_json())["label"] == "viewpoint" and Annotation.from_dict(json.loads(view.to_json())) == view
    )
    with pytest.raises(DatasetError, match="record r01: carries no pose \\(label 'viewpoint'\\)"):
        _ = view.pose


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"label": "maybe"}, "label must be one of"),
        ({"label": "viewpoint", "viewpoint": "rear"}, "must have null"),
        ({"label": "viewpoint", "azimuth": None, "elevation": None, "theta": None}, "needs viewpoint in"),
        ({"viewpoint": "rear"}, "viewpoint is only allowed with label 'viewpoint'"),
        (
            {"label": "none", "azimuth": None, "elevation": None, "theta": None, "distance": True},
            "distance must be a finite",
        ),
    ],
)
def test_the_label_kinds_rules(change, message):
    with pytest.raises(DatasetError, match=f"^x: .*{message}"):
        record(**change).validate("x")


def test_from_dict_names_missing_and_unknown_fields():
    d = asdict(record())
    del d["focal"]
    with pytest.raises(DatasetError, match=r"f:2: record lacks \['focal'\]"):
        Annotation.from_dict(d, "f:2")
    with pytest.raises(DatasetError, match=r"f:2: record has unknown fields \['colour'\]"):
        Annotation.from_dict({**asdict(record()), "colour": 1}, "f:2")
