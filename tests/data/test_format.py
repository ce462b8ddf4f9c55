"""The dataset format: crop sizes, a write/read round trip, the atomic writer, and every refusal the
module documents (each naming the file)."""

import json
import math
from collections import Counter
from dataclasses import asdict, replace

import numpy as np
import pytest
from PIL import Image

from nvsm.data.format import (
    FORMAT_NAME,
    FORMAT_VERSION,
    SPLITS_DIR,
    Annotation,
    Dataset,
    DatasetError,
    DatasetWriter,
    ErrorPolicy,
    crop_size,
    hash_tree,
    open_image,
    read_text_lines,
    write_conversion,
)


def record(i: int, category="car", level=0, instance=None, **kw) -> Annotation:
    base = dict(
        id=f"r{i:02d}",
        image="",
        category=category,
        azimuth=0.1 * i,
        elevation=0.2,
        theta=-0.05,
        distance=5.0,
        focal=750.0,
        principal=[21.0, 8.0],
        bbox=[2.0, 1.0, 40.0, 15.5],
        height=16,
        width=42,
        instance=instance or f"inst{i % 2}",
        source="synthetic",
        occlusion_level=level,
        occlusion=None if level == 0 else 0.3,
        extra={"k": [i, "x"]},
    )
    base.update(kw)
    return Annotation(**base)


def picture(i: int) -> Image.Image:
    rng = np.random.default_rng(i)
    return Image.fromarray(rng.integers(0, 256, (16, 42, 3), dtype=np.uint8))


def test_crop_size():
    assert crop_size("car") == (256, 672)
    assert crop_size("car", 0.25) == (64, 168)  # 168 = 21 x 8: a stride-8 grid tiles it
    assert crop_size("aeroplane", 0.1) == (32, 104)  # 32 x 102.4, rounded to multiples of 8
    assert crop_size("car", 0.01) == (8, 8)  # never below one multiple
    assert crop_size("car", 0.3, multiple=16) == (80, 208)  # 76.8 = 4.8 x 16 -> 5 x 16, 201.6 = 12.6 x 16 -> 13 x 16
    with pytest.raises(ValueError, match="category: unknown 'zeppelin'"):
        crop_size("zeppelin")
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="scale"):
            crop_size("car", bad)


def test_round_trip(tmp_path):
    out = tmp_path / "ds"
    recs = {
        ("car", "train"): [record(3), record(1), record(2, level=2)],
        ("car", "test"): [record(4, level=1)],
        ("boat", "train"): [record(5, category="boat")],
    }
    masks = {}
    half = Image.fromarray(((np.arange(42)[None] > 20) * np.ones((16, 1)) * 255).astype(np.uint8))
    with DatasetWriter(out, source="synthetic", generator={"seed": 7}) as w:
        for (_, split), rs in recs.items():
            for r in rs:
                m = half if r.id == "r01" else None
                w.add(r, picture(int(r.id[1:])), split=split, mask=m)
                masks[r.id] = m
    ds = Dataset(out)
    assert ds.categories == ["boat", "car"] and ds.splits("car") == ["test", "train"]
    assert ds.splits("boat") == ["train"]
    assert (ds.meta["format"], ds.meta["version"], ds.meta["source"]) == (FORMAT_NAME, FORMAT_VERSION, "synthetic")
    assert ds.meta["generator"] == {"seed": 7}
    want = {"images": 3, "instances": 2, "occlusion_levels": {"0": 2, "2": 1}, "labels": {"pose": 3}}
    assert ds.meta["categories"]["car"]["splits"]["train"] == want
    assert ds.meta["content_sha256"] == hash_tree(out)
    train = ds.split("car", "train")
    assert [r.id for r in train] == ["r01", "r02", "r03"]  # sorted by id
    for (cat, split), rs in recs.items():
        back = ds.split(cat, split).by_id()
        for r in rs:
            got = back[r.id]
            assert got == r  # every field, the paths the writer set included
            assert got.image == f"images/{r.id}.png" and got.pose == [r.azimuth, r.elevation, r.theta, r.distance]
            sp = ds.split(cat, split)
            assert np.array_equal(np.asarray(sp.load_image(got)), np.asarray(picture(int(r.id[1:]))))  # PNG: lossless
            if masks[r.id] is None:
                assert got.mask is None and sp.mask_path(got) is None
            else:
                assert np.array_equal(np.asarray(Image.open(sp.mask_path(got))), np.asarray(masks[r.id]))
    assert ds.split("car", "train") is train  # cached
    # the records file is one sorted JSON object a line
    lines = (out / "car" / "train" / "annotations.jsonl").read_text().splitlines()
    assert [json.loads(x)["id"] for x in lines] == ["r01", "r02", "r03"]
    assert lines[0] == train.records[0].to_json()
    # pose records are written as in version 1: without the default label "pose" and viewpoint null
    assert json.loads(lines[0]) == {
        k: v for k, v in asdict(train.records[0]).items() if k not in ("label", "viewpoint")
    }


def test_jpeg_images(tmp_path):
    ramp = np.zeros((16, 42, 3), np.uint8)
    ramp[..., 0] = np.linspace(0, 255, 42)[None]
    ramp[..., 2] = np.linspace(0, 255, 16)[:, None]
    with DatasetWriter(tmp_path / "j", source="kitti", image_format="jpg") as w:
        w.add(record(1, source="kitti"), Image.fromarray(ramp), split="train")
    split = Dataset(tmp_path / "j").split("car", "train")
    assert split.records[0].image == "images/r01.jpg"
    assert Image.open(split.image_path(split.records[0])).format == "JPEG"
    diff = np.abs(np.asarray(split.load_image(split.records[0]), int) - ramp.astype(int))
    assert diff.mean() < 3  # quality 95 on a smooth picture


def test_content_hash(tmp_path):
    out = tmp_path / "ds"
    with DatasetWriter(out, source="synthetic") as w:
        w.add(record(1), picture(1), split="train")
    h = hash_tree(out)
    assert h == Dataset(out).meta["content_sha256"] and len(h) == 64
    (out / SPLITS_DIR).mkdir()
    (out / SPLITS_DIR / "car_3.json").write_text("[]")  # few-shot split files are not content
    (out / "dataset.json").write_text((out / "dataset.json").read_text() + " ")
    assert hash_tree(out) == h
    img = out / "car" / "train" / "images" / "r01.png"
    picture(2).save(img)
    assert hash_tree(out) != h


def test_writer_is_atomic(tmp_path):
    out = tmp_path / "ds"
    # a failure inside the block leaves nothing behind
    with pytest.raises(RuntimeError, match="boom"):
        with DatasetWriter(out, source="synthetic") as w:
            w.add(record(1), picture(1), split="train")
            raise RuntimeError("boom")
    assert not out.exists() and list(tmp_path.iterdir()) == []
    with DatasetWriter(out, source="synthetic", generator={"v": 1}) as w:
        w.add(record(1), picture(1), split="train")
    with pytest.raises(FileExistsError, match="--overwrite"):
        DatasetWriter(out, source="synthetic")
    # a failed overwrite keeps the old dataset as it was
    with pytest.raises(RuntimeError):
        with DatasetWriter(out, source="synthetic", generator={"v": 2}, overwrite=True) as w:
            w.add(record(2), picture(2), split="train")
            raise RuntimeError("boom")
    assert Dataset(out).meta["generator"] == {"v": 1}
    assert [r.id for r in Dataset(out).split("car", "train")] == ["r01"]
    # a finished overwrite replaces it whole
    with DatasetWriter(out, source="synthetic", generator={"v": 3}, overwrite=True) as w:
        w.add(record(2), picture(2), split="test")
    ds = Dataset(out)
    assert ds.meta["generator"] == {"v": 3} and ds.splits("car") == ["test"] and not (out / "car" / "train").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]  # no temporary or old folder left


def test_writer_refusals(tmp_path):
    with pytest.raises(ValueError, match="source: must be one of"):
        DatasetWriter(tmp_path / "x", source="flickr")
    with pytest.raises(DatasetError, match="car/train: duplicate record ids"):
        with DatasetWriter(tmp_path / "dup", source="synthetic") as w:
            w.add(record(1), picture(1), split="train")
            w.add(record(1, azimuth=2.0), picture(2), split="train")
    assert not (tmp_path / "dup").exists() and list(tmp_path.iterdir()) == []
    with pytest.raises(DatasetError, match="record r01: azimuth must be a finite number"):
        with DatasetWriter(tmp_path / "nan", source="synthetic") as w:
            w.add(record(1, azimuth=float("nan")), picture(1), split="train")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(azimuth=float("inf")), "azimuth must be a finite number"),
        (dict(elevation="0.3"), "elevation must be a finite number"),
        (dict(distance=0.0), "distance and focal must be positive"),
        (dict(focal=-3.0), "distance and focal must be positive"),
        (dict(principal=[1.0]), r"principal must be 2 finite numbers, got \[1.0\]"),
        (dict(bbox=[0, 0, 1]), r"bbox must be 4 finite numbers, got \[0, 0, 1\]"),
        (dict(principal=5), "principal must be 2 finite numbers, got 5"),
        (dict(height="128"), "height must be a whole number >= 1, got '128'"),
        (dict(occlusion=2.0), r"occlusion must be null or a number in \[0, 1\]"),
        (dict(source="web"), "source must be one of"),
    ],
)
def test_record_refusals(change, message):
    d = asdict(record(1))
    d.update(change)
    with pytest.raises(DatasetError, match=f"^here.jsonl:3: {message}"):
        Annotation.from_dict(d, where="here.jsonl:3")


def test_record_fields():
    d = asdict(record(1))
    assert Annotation.from_dict(d) == record(1)
    for k in ("occlusion_level", "occlusion", "mask", "extra"):  # optional: their defaults
        del d[k]
    a = Annotation.from_dict(d)
    assert (a.occlusion_level, a.occlusion, a.mask, a.extra) == (0, None, None, {})
    with pytest.raises(DatasetError, match=r"f:1: record lacks \['focal', 'height'\]"):
        Annotation.from_dict({k: v for k, v in d.items() if k not in ("focal", "height")}, where="f:1")
    with pytest.raises(DatasetError, match=r"f:1: record has unknown fields \['colour'\]"):
        Annotation.from_dict({**d, "colour": "red"}, where="f:1")


@pytest.fixture
def small(tmp_path):
    out = tmp_path / "ds"
    with DatasetWriter(out, source="synthetic") as w:
        for i in (1, 2):
            w.add(record(i), picture(i), split="train")
    return out


def test_reader_refusals(small, tmp_path):
    missing = tmp_path / "nothing" / "dataset.json"
    with pytest.raises(DatasetError, match=f"{missing}: not found; is .* an nvsm dataset"):
        Dataset(tmp_path / "nothing")
    meta = json.loads((small / "dataset.json").read_text())
    other = tmp_path / "other"
    other.mkdir()
    (other / "dataset.json").write_text(json.dumps({**meta, "format": "coco"}))
    with pytest.raises(DatasetError, match="format is 'coco', expected 'nvsm-dataset'"):
        Dataset(other)
    (other / "dataset.json").write_text(json.dumps({**meta, "version": FORMAT_VERSION + 1}))
    msg = rf"format version {FORMAT_VERSION + 1} but this nvsm reads versions \[1, 2\]; rebuild"
    with pytest.raises(DatasetError, match=msg):
        Dataset(other)
    ds = Dataset(small)
    with pytest.raises(DatasetError, match=r"no category 'boat'; it has \['car'\]"):
        ds.split("boat", "train")
    with pytest.raises(DatasetError, match=r"car/test/annotations.jsonl: not found; splits of 'car': \['train'\]"):
        ds.split("car", "test")
    # a bad line names the file and the line number
    ann = small / "car" / "train" / "annotations.jsonl"
    lines = ann.read_text().splitlines()
    ann.write_text(lines[0] + "\n\n{not json\n")
    with pytest.raises(DatasetError, match=f"{ann}:3: not JSON"):
        Dataset(small).split("car", "train")
    bad = json.loads(lines[1])
    bad["distance"] = -5
    ann.write_text(lines[0] + "\n" + json.dumps(bad) + "\n")
    with pytest.raises(DatasetError, match=f"{ann}:2: distance and focal must be positive"):
        Dataset(small).split("car", "train")


def test_images_and_text_files(small, tmp_path):
    split = Dataset(small).split("car", "train")
    rec = split.records[0]
    assert open_image(split.image_path(rec)).mode == "RGB"
    with pytest.raises(DatasetError, match="nope.png: image not found"):
        open_image(tmp_path / "nope.png")
    # a truncated PNG fails when opened, not later
    data = split.image_path(rec).read_bytes()
    cut = tmp_path / "cut.png"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(DatasetError, match="cut.png: cannot read image"):
        open_image(cut)
    garbage = tmp_path / "g.png"
    garbage.write_bytes(b"not an image at all")
    with pytest.raises(DatasetError, match="g.png: cannot read image"):
        open_image(garbage)
    with pytest.raises(DatasetError, match=r"g.png: the image resolves to .*, outside .*car/train"):
        split.load_image(replace(rec, image=str(garbage)))  # a split reads only inside its folder
    p = tmp_path / "labels.txt"
    p.write_text("a\nb\n")
    assert read_text_lines(p, "label file") == ["a", "b"]
    with pytest.raises(DatasetError, match="missing.txt: label file not found"):
        read_text_lines(tmp_path / "missing.txt", "label file")
    p.write_bytes(b"\xff\xfe\xfa")
    with pytest.raises(DatasetError, match="labels.txt: calibration file is not UTF-8 text"):
        read_text_lines(p, "calibration file")


def test_error_policy(caplog):
    with pytest.raises(ValueError, match="on_error: must be one of"):
        ErrorPolicy("ignore")
    stop = ErrorPolicy("stop")
    with pytest.raises(DatasetError, match="bad line"):
        stop("bad line")
    with pytest.raises(DatasetError, match="deeper"):
        stop.caught(DatasetError("deeper"))
    skip = ErrorPolicy("skip")
    with caplog.at_level("WARNING", logger="nvsm.data.format"):
        skip("bad line")
        skip.caught(DatasetError("deeper"))
    assert skip.skipped == ["bad line", "deeper"] and "skipped: bad line" in caplog.text


def test_write_conversion(tmp_path):
    def convert(writer, i):
        if i == 2:
            raise DatasetError(f"item {i}: unreadable")
        writer.add(record(i), picture(i), split="train")
        counts["kept"] += 1

    counts = Counter()
    gen = {"converter": "test"}
    out = write_conversion(
        tmp_path / "c",
        "synthetic",
        gen,
        [1, 2, 3],
        convert,
        ErrorPolicy("skip"),
        counts,
        nothing_kept="nothing",
        overwrite=False,
        progress=False,
        unit="item",
    )
    ds = Dataset(out)
    assert [r.id for r in ds.split("car", "train")] == ["r01", "r03"]
    assert ds.meta["generator"] == {"converter": "test", "counts": {"kept": 2, "skipped_errors": 1}}
    # stop: the first bad item ends it and nothing is written
    counts = Counter()
    with pytest.raises(DatasetError, match="item 2: unreadable"):
        write_conversion(
            tmp_path / "s",
            "synthetic",
            {},
            [1, 2, 3],
            convert,
            ErrorPolicy("stop"),
            counts,
            nothing_kept="nothing",
            overwrite=False,
            progress=False,
            unit="item",
        )
    assert not (tmp_path / "s").exists()
    # nothing kept: refused with the caller's message, nothing written
    counts = Counter()
    with pytest.raises(DatasetError, match="no item passed"):
        write_conversion(
            tmp_path / "n",
            "synthetic",
            {},
            [2],
            convert,
            ErrorPolicy("skip"),
            counts,
            nothing_kept="no item passed",
            overwrite=False,
            progress=False,
            unit="item",
        )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c"]
    assert math.isclose(ds.split("car", "train").records[1].azimuth, 0.3)
