"""Writing a dataset (nvsm.data.writer): the content hash by hand, the target checks before any
work, unsafe names refused before anything is written, masks and JPEG images, and a dataset that a
killed writer had moved aside put back. The atomic replacement and its failures are in
``test_format.py`` beside the reader."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest
from PIL import Image
from test_format import record as format_record

from nvsm.data import writer as W
from nvsm.data.records import Annotation, DatasetError
from nvsm.data.writer import SPLITS_DIR, DatasetWriter, hash_tree


def record(i: int, **kw) -> Annotation:
    """:func:`test_format.record` with this file's id, pose and instance, and no extra fields."""
    return format_record(i, **{"id": f"r{i}", "azimuth": 0.5, "theta": 0.0, "instance": "i", "extra": {}, **kw})


def picture() -> Image.Image:
    return Image.fromarray(np.random.default_rng(0).integers(0, 256, (16, 42, 3), dtype=np.uint8))


def test_the_content_hash_is_over_sorted_names_and_bytes_but_not_the_metadata(tmp_path):
    (tmp_path / "car" / "train").mkdir(parents=True)
    (tmp_path / "car" / "train" / "b.txt").write_bytes(b"B")
    (tmp_path / "car" / "a.txt").write_bytes(b"A")
    (tmp_path / "dataset.json").write_text("{}")
    (tmp_path / SPLITS_DIR).mkdir()
    (tmp_path / SPLITS_DIR / "car_7.json").write_text("[]")
    expected = hashlib.sha256(b"car/a.txt" + b"A" + b"car/train/b.txt" + b"B").hexdigest()
    assert hash_tree(tmp_path) == expected
    (tmp_path / "car" / "a.txt").rename(tmp_path / "car" / "c.txt")  # a file's name is content too
    assert hash_tree(tmp_path) != expected


def test_the_target_is_checked_before_any_work(tmp_path):
    (tmp_path / "file").write_text("")
    with pytest.raises(DatasetError, match="file: is a file, not a dataset folder"):
        DatasetWriter.check_target(tmp_path / "file", overwrite=True)
    (tmp_path / "ds").mkdir()
    with pytest.raises(FileExistsError, match="pass --overwrite"):
        DatasetWriter.check_target(tmp_path / "ds")
    DatasetWriter.check_target(tmp_path / "ds", overwrite=True)
    DatasetWriter.check_target(tmp_path / "new")


@pytest.mark.parametrize(("change", "split"), [({"id": "../r1"}, "train"), ({"category": "a/b"}, "train"), ({}, "..")])
def test_unsafe_names_are_refused_before_anything_is_written(tmp_path, change, split):
    with pytest.raises(DatasetError, match="is not a plain name"):
        with DatasetWriter(tmp_path / "ds", source="synthetic") as w:
            w.add(record(1, **change), picture(), split=split)
    assert list(tmp_path.iterdir()) == []


def test_masks_and_jpeg_images_are_written_beside_the_records(tmp_path):
    out = tmp_path / "ds"
    with DatasetWriter(out, source="photos", image_format="jpg") as w:
        rec = w.add(
            record(1, occlusion_level=2, occlusion=0.5), picture(), split="test", mask=Image.new("L", (42, 16), 255)
        )
        w.add(record(2, instance="j"), picture(), split="test")
    assert (rec.image, rec.mask) == ("images/r1.jpg", "masks/r1.png")
    lines = (out / "car" / "test" / "annotations.jsonl").read_text().splitlines()
    assert [json.loads(x)["id"] for x in lines] == ["r1", "r2"] and json.loads(lines[1])["mask"] is None
    with Image.open(out / "car" / "test" / "masks" / "r1.png") as m:
        assert m.mode == "L" and m.getpixel((0, 0)) == 255
    split = json.loads((out / "dataset.json").read_text())["categories"]["car"]["splits"]["test"]
    assert split == {"images": 2, "instances": 2, "occlusion_levels": {"0": 1, "2": 1}, "labels": {"pose": 2}}


def test_a_dataset_a_killed_writer_moved_aside_is_put_back(tmp_path, monkeypatch, caplog):
    out = tmp_path / "ds"
    (tmp_path / ".ds.old-111").mkdir()  # moved aside by process 111, which no longer runs
    (tmp_path / ".ds.old-111" / "dataset.json").write_text("{}")
    (tmp_path / ".ds.old-222").mkdir()  # process 222 still runs: its folder is left alone
    monkeypatch.setattr(W, "process_alive", lambda pid: pid == 222)
    DatasetWriter.restore_moved_aside(out)
    assert (out / "dataset.json").is_file() and (tmp_path / ".ds.old-222").is_dir()
    assert "restored the dataset a killed writer had moved aside" in caplog.text
    DatasetWriter.restore_moved_aside(out)  # out exists: nothing to do
    assert (tmp_path / ".ds.old-222").is_dir()
