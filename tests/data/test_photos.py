"""`nvsm data photos` on tiny generated photos, the format's label kinds, and eval's coarse report."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from common import shared_data
from nvsm.cli import main
from nvsm.data.format import Annotation, Dataset, DatasetError, crop_size
from nvsm.data.photos import clip_box, convert_photos, crop_scale_for_box, reference_box
from nvsm.evaluation import evaluate, metrics_markdown
from nvsm.model import ModelConfig, PoseModel
from nvsm.pose import PoseConfig

SCALE = 0.25  # car crop 64 x 168
REAL_PHOTOS = shared_data("data", "real_car_photos")


def photo(path: Path, size=(80, 60), colour=(200, 40, 40)) -> None:
    """A photo with a bright rectangle (the 'object') at x 20..60, y 20..40 on grey."""
    a = np.full((size[1], size[0], 3), 90, np.uint8)
    a[20:40, 20:60] = colour
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(a).save(path, quality=95)


def write_index(root: Path, rows: list, name="index.jsonl") -> Path:
    p = root / name
    p.write_text("".join((r if isinstance(r, str) else json.dumps(r)) + "\n" for r in rows))
    return p


@pytest.fixture
def photos(tmp_path):
    root = tmp_path / "photos"
    for i in range(7):
        photo(root / "images" / f"p{i}.jpg")
    rows = [
        {
            "file": "images/p0.jpg",
            "dataset": "cars",
            "bbox": None,
            "viewpoint": None,
            "width": 80,
            "height": 60,
            "sha256": "x",
        },
        {"file": "images/p1.jpg", "dataset": "cars", "bbox": [20, 20, 60, 40]},
        {"file": "images/p2.jpg", "dataset": "cars"},
        {"file": "images/p3.jpg", "dataset": "web", "viewpoint": "front_left"},
        {"file": "images/p4.jpg", "dataset": "web", "viewpoint": "rear"},
        {
            "file": "images/p5.jpg",
            "dataset": "web",
            "viewpoint": "front",
            "bbox": [-10, 10, 50, 50],
        },  # partly outside: clipped
        {"file": "images/p6.jpg", "dataset": "posed", "azimuth_deg": 90, "elevation_deg": 10, "theta_deg": 0},
    ]
    return root, write_index(root, rows)


def test_convert_record_kinds_and_splits(photos, tmp_path):
    root, index = photos
    out = convert_photos(index, root, tmp_path / "ds", scale=SCALE, progress=False)
    ds = Dataset(out)
    assert ds.meta["version"] == 2 and ds.meta["source"] == "photos"
    assert ds.splits("car") == ["test", "train"]  # unlabelled -> train, labelled -> test, never mixed
    train, test = ds.split("car", "train"), ds.split("car", "test")
    assert {r.id for r in train} == {"p0", "p1", "p2"} and all(r.label == "none" and r.azimuth is None for r in train)
    by = test.by_id()
    assert by["p3"].label == "viewpoint" and by["p3"].viewpoint == "front_left" and by["p3"].azimuth is None
    assert (
        by["p6"].label == "pose"
        and by["p6"].azimuth == pytest.approx(math.pi / 2)
        and by["p6"].elevation == pytest.approx(math.radians(10))
    )
    assert ds.meta["categories"]["car"]["splits"]["test"]["labels"] == {"pose": 1, "viewpoint": 3}
    h, w = crop_size("car", SCALE)
    for r in [*train, *test]:
        assert (
            (r.height, r.width) == (h, w)
            and r.principal == [w / 2, h / 2]
            and r.focal == 3000 * SCALE
            and r.distance == 5
        )
        assert Image.open(train.image_path(r) if r.label == "none" else test.image_path(r)).size == (w, h)
        b = r.bbox  # the box is centred on the crop
        assert (b[0] + b[2]) / 2 == pytest.approx(w / 2) and (b[1] + b[3]) / 2 == pytest.approx(h / 2)
    # fit "object": the 40x20 box scaled to the cuboid's reference box, limited by the tighter side
    wr, hr = reference_box("car", SCALE)
    r1 = train.by_id()["p1"]
    s = min(wr / 40, hr / 20)
    assert r1.extra["crop_scale"] == pytest.approx(s)
    assert r1.bbox[2] - r1.bbox[0] == pytest.approx(40 * s) and r1.bbox[3] - r1.bbox[1] == pytest.approx(20 * s)
    # the red object lands centred in the crop
    a = np.asarray(train.load_image(r1)).astype(int)
    assert a[h // 2, w // 2, 0] > 150 and a[h // 2, w // 2, 1] < 100
    # whole photo when the box is null; the clipped box is said so
    assert train.by_id()["p0"].extra["source_bbox"] is None and train.by_id()["p0"].extra["index"] == {"sha256": "x"}
    assert by["p5"].extra["box_clipped"] is True and ds.meta["generator"]["counts"]["box_clipped"] == 1
    # no pose on a record without one
    with pytest.raises(DatasetError, match="carries no pose"):
        _ = by["p3"].pose
    assert by["p6"].pose[0] == pytest.approx(math.pi / 2)


def test_fit_crop_aspect_and_options(photos, tmp_path):
    root, index = photos
    out = convert_photos(
        index,
        root,
        tmp_path / "ds",
        scale=SCALE,
        fit="crop",
        fill=0.5,
        aspect_for={"cars": 2.0},
        datasets=["cars"],
        split_name="pool",
        progress=False,
    )
    ds = Dataset(out)
    assert ds.splits("car") == ["pool"]
    r1 = ds.split("car", "pool").by_id()["p1"]
    h, w = crop_size("car", SCALE)
    # stretched 2x: the box is 80x20 photo pixels; the object spans half of it: its 40x10 box fills the crop
    s = min(w / 80, h / 20) / 0.5
    assert (
        r1.extra["aspect"] == 2.0
        and r1.bbox[2] - r1.bbox[0] == pytest.approx(80 * s)
        and r1.bbox[3] - r1.bbox[1] == pytest.approx(20 * s)
    )
    # split by index dataset
    ds2 = Dataset(convert_photos(index, root, tmp_path / "ds2", scale=SCALE, split_by="dataset", progress=False))
    assert ds2.splits("car") == ["cars", "posed", "web"]
    with pytest.raises(ValueError, match="datasets"):
        convert_photos(index, root, tmp_path / "ds3", datasets=["nope"], progress=False)
    with pytest.raises(ValueError, match="fit"):
        convert_photos(index, root, tmp_path / "ds3", fit="stretch", progress=False)
    with pytest.raises(FileExistsError):
        convert_photos(index, root, out, progress=False)


def test_sideways_phone_photo_converts_upright(tmp_path):
    """A photo stored sideways with EXIF Orientation 6 (turn 90 degrees clockwise to view) converts as a
    viewer shows it, as ``nvsm predict`` reads it: its index size and box refer to the upright photo, and
    its crop is the crop of the upright photo."""
    root = tmp_path / "photos"
    photo(root / "upright.png", size=(200, 120))
    upright = np.asarray(Image.open(root / "upright.png"))
    exif = Image.Exif()
    exif[0x0112] = 6
    Image.fromarray(np.rot90(upright, 1).copy()).save(root / "phone.jpg", exif=exif, quality=95)  # stored 120x200
    box = [20, 20, 60, 40]
    rows = [{"file": f, "bbox": box, "width": 200, "height": 120} for f in ("upright.png", "phone.jpg")]
    index = write_index(root, rows)
    split = Dataset(convert_photos(index, root, tmp_path / "ds", scale=SCALE, split_name="all", progress=False)).split(
        "car", "all"
    )
    got, want = split.by_id()["phone"], split.by_id()["upright"]
    assert got.extra["source_size"] == [200, 120] and got.bbox == want.bbox
    diff = np.abs(np.asarray(split.load_image(got), dtype=int) - np.asarray(split.load_image(want), dtype=int))
    assert diff.mean() < 3  # JPEG noise only; the sideways pixels would differ everywhere


def test_fit_ratios_known_answers():
    from nvsm.data.photos import fit_ratios

    wr, hr = reference_box("car", SCALE)
    assert (wr, hr) == pytest.approx(reference_box("car", SCALE, 0.0))  # the default reference elevation is 0
    assert reference_box("car", SCALE, 10.0)[1] > hr  # a higher camera sees the top: a taller box
    c = (84.0, 32.0)
    exact = Annotation.from_dict(base_record(bbox=[c[0] - wr / 2, c[1] - hr / 2, c[0] + wr / 2, c[1] + hr / 2]))
    # twice as far: half the box, and normalising it to distance 5 doubles it again
    far = Annotation.from_dict(
        base_record(distance=10.0, bbox=[c[0] - wr / 4, c[1] - hr / 4, c[0] + wr / 4, c[1] + hr / 4])
    )
    # a side view twice as wide as tall: limited by its width, half the reference -> the fit doubles it
    side = Annotation.from_dict(base_record(bbox=[0, 0, wr / 2, hr / 8]))
    assert fit_ratios([exact, far, side], (wr, hr)) == pytest.approx([1.0, 1.0, 2.0])
    with pytest.raises(ValueError, match="needs records with a pose"):
        fit_ratios(
            [Annotation.from_dict(base_record(azimuth=None, elevation=None, theta=None, label="none"))], (wr, hr)
        )


def test_box_clipping():
    assert clip_box((-5, 0, 50, 70), 80, 60) == ((0.0, 0.0, 50.0, 60.0), True)
    assert clip_box((1, 2, 3, 4), 80, 60) == ((1, 2, 3, 4), False)
    with pytest.raises(ValueError, match="outside"):
        clip_box((90, 0, 100, 10), 80, 60)
    with pytest.raises(ValueError, match="fill"):
        crop_scale_for_box((10, 10), "car", fill=0)


@pytest.mark.parametrize(
    "line, match",
    [
        ("{not json", "not JSON"),
        ('["images/p1.jpg"]', "JSON object"),
        ('{"bbox": null}', "needs 'file'"),
        ('{"file": "../x.jpg"}', "relative path"),
        ('{"file": "/etc/x.jpg"}', "relative path"),
        ('{"file": "images/p1.jpg", "viewpoint": "frontal"}', "viewpoint 'frontal'"),
        ('{"file": "images/p1.jpg", "bbox": [1, 2, 3]}', "bbox must be"),
        ('{"file": "images/p1.jpg", "bbox": [10, 2, 3, 8]}', "empty"),
        ('{"file": "images/p1.jpg", "azimuth_deg": 10}', "pose needs"),
        (
            '{"file": "images/p1.jpg", "viewpoint": "rear", "azimuth_deg": 1, "elevation_deg": 2, "theta_deg": 3}',
            "not both",
        ),
        ('{"file": "images/p1.jpg", "width": -3}', "width"),
        ('{"file": "images/p0.jpg"}', "repeats line 1"),
        ('{"file": "images/p1.jpg", "width": 81, "height": 60}', "the index says 81x60"),
        ('{"file": "images/missing.jpg"}', "not found"),
        ('{"file": "images/p1.jpg", "bbox": [100, 100, 120, 120]}', "outside"),
    ],
)
def test_bad_index_lines_name_file_and_line(photos, tmp_path, line, match):
    root, _ = photos
    index = write_index(root, ['{"file": "images/p0.jpg"}', "", line], name="bad.jsonl")
    with pytest.raises(DatasetError, match=match) as e:
        convert_photos(index, root, tmp_path / "ds", scale=SCALE, progress=False)
    assert f"{index}:3" in str(e.value) or "missing.jpg" in str(e.value)
    assert not (tmp_path / "ds").exists()  # nothing half-written
    # skipped with on_error="skip": the good line is kept and the bad one counted
    out = convert_photos(index, root, tmp_path / "ds", scale=SCALE, on_error="skip", progress=False)
    assert Dataset(out).meta["generator"]["counts"]["skipped_errors"] == 1


def test_cli_and_missing_index(photos, tmp_path):
    root, index = photos
    assert (
        main(
            [
                "data",
                "photos",
                "--index",
                str(index),
                "--root",
                str(root),
                "--out",
                str(tmp_path / "c"),
                "--scale",
                str(SCALE),
                "--no-progress",
            ]
        )
        == 0
    )
    assert "viewpoint 3" in (tmp_path / "c" / "CARD.md").read_text()
    assert (
        main(["data", "photos", "--index", str(root / "none.jsonl"), "--root", str(root), "--out", str(tmp_path / "d")])
        == 2
    )
    assert (
        main(
            [
                "data",
                "photos",
                "--index",
                str(index),
                "--root",
                str(root),
                "--out",
                str(tmp_path / "e"),
                "--aspect-for",
                "x",
            ]
        )
        == 2
    )


def base_record(**kw):
    d = dict(
        id="a",
        image="images/a.png",
        category="car",
        azimuth=0.1,
        elevation=0.2,
        theta=0.0,
        distance=5.0,
        focal=750.0,
        principal=[84.0, 32.0],
        bbox=[0.0, 0.0, 10.0, 10.0],
        height=64,
        width=168,
        instance="a",
        source="photos",
    )
    d.update(kw)
    return d


def test_format_validates_label_kinds():
    pose = Annotation.from_dict(base_record())
    assert (
        pose.label == "pose"
        and "label" not in json.loads(pose.to_json())
        and "viewpoint" not in json.loads(pose.to_json())
    )
    vp = Annotation.from_dict(
        base_record(azimuth=None, elevation=None, theta=None, label="viewpoint", viewpoint="rear")
    )
    assert json.loads(vp.to_json())["viewpoint"] == "rear"
    Annotation.from_dict(base_record(azimuth=None, elevation=None, theta=None, label="none"))
    for bad, match in [
        (dict(label="viewpoint", viewpoint="rear"), "must have null"),
        (dict(azimuth=None, elevation=None, theta=None, label="viewpoint"), "needs viewpoint"),
        (dict(azimuth=None, elevation=None, theta=None, label="viewpoint", viewpoint="up"), "needs viewpoint"),
        (dict(viewpoint="rear"), "only allowed"),
        (dict(azimuth=None), "azimuth must be a finite number"),
        (dict(label="coarse"), "label must be one of"),
        (dict(azimuth=None, elevation=None, theta=None, label="none", distance=None), "distance"),
    ]:
        with pytest.raises(DatasetError, match=match):
            Annotation.from_dict(base_record(**bad), where="x.jsonl:1")


def test_version_1_datasets_still_read(photos, tmp_path):
    root, index = photos
    out = convert_photos(index, root, tmp_path / "ds", scale=SCALE, datasets=["posed"], progress=False)
    meta = json.loads((out / "dataset.json").read_text())
    (out / "dataset.json").write_text(json.dumps({**meta, "version": 1}))
    assert Dataset(out).split("car", "test").records[0].label == "pose"
    (out / "dataset.json").write_text(json.dumps({**meta, "version": 3}))
    with pytest.raises(DatasetError, match="version"):
        Dataset(out)


def tiny_model(scale=SCALE) -> PoseModel:
    from nvsm.mesh import CATEGORY_DIMENSIONS

    torch.manual_seed(0)
    cfg = ModelConfig(
        category="car",
        cuboid_ranges=CATEGORY_DIMENSIONS["car"],
        crop_size=crop_size("car", scale),
        focal=3000 * scale,
        dim=16,
        n_vertices=200,
        clutter_size=32,
    )
    return PoseModel(cfg, pretrained=False).eval()


def test_eval_coarse_report(photos, tmp_path):
    root, index = photos
    ds = Dataset(convert_photos(index, root, tmp_path / "ds", scale=SCALE, progress=False))
    model = tiny_model()
    pc = PoseConfig(steps=1, backend="torch")
    res = evaluate(model, ds.split("car", "test"), pc, progress=False)
    assert res["labels"] == {"pose": 1, "viewpoint": 3} and res["overall"]["n"] == 1
    cv = res["coarse_viewpoint"]
    assert (
        cv["n"] == 3
        and set(cv["per_view"]) == {"front", "front_left", "rear"}
        and np.array(cv["confusion"]).sum() + cv["n_failed"] == 3
    )
    preds = {p["id"]: p for p in res["predictions"]}
    assert (
        preds["p3"]["viewpoint"] == "front_left"
        and preds["p3"]["error_deg"] is None
        and preds["p6"]["error_deg"] is not None
    )
    md = metrics_markdown(res, "t")
    assert "8-bin viewpoint accuracy" in md and "Acc@pi/6" in md
    # an unlabelled split is refused with a clear message
    with pytest.raises(ValueError, match="unlabelled split cannot be evaluated"):
        evaluate(model, ds.split("car", "train"), pc, progress=False)
    # crops of another scale are refused
    with pytest.raises(ValueError, match="crop scale 0.125"):
        evaluate(tiny_model(0.125), ds.split("car", "test"), pc, progress=False)
    # the command: JSON and markdown with the coarse report; an unlabelled split exits 2
    run = tmp_path / "run"
    run.mkdir()
    model.save(run / "model.pt", "nemo")
    assert (
        main(["eval", "--run", str(run), "--data", str(ds.root), "--steps", "1", "--backend", "torch", "--no-progress"])
        == 0
    )
    js = json.loads(next(run.glob("eval_*.json")).read_text())
    assert js["coarse_viewpoint"]["n"] == 3 and "Confusion" in next(run.glob("eval_*.md")).read_text()
    assert (
        main(["eval", "--run", str(run), "--data", str(ds.root), "--split", "train", "--steps", "1", "--no-progress"])
        == 2
    )


@pytest.mark.slow  # ~7-15 s: decodes 1813 photos
@pytest.mark.skipif(
    REAL_PHOTOS is None or not (REAL_PHOTOS / "index.jsonl").is_file(),
    reason="real photos not found ($NVSM_SHARED/data/real_car_photos)",
)
def test_convert_real_car_photos(tmp_path):
    src = REAL_PHOTOS
    ds = Dataset(convert_photos(src / "index.jsonl", src, tmp_path / "real", progress=False))
    splits = ds.meta["categories"]["car"]["splits"]
    assert splits["train"]["images"] == 588 and splits["train"]["labels"] == {"none": 588}
    assert splits["test"]["images"] == 1225 and splits["test"]["labels"] == {"viewpoint": 1225}
    test = ds.split("car", "test")
    from collections import Counter

    assert Counter(r.viewpoint for r in test) == {
        "front": 186,
        "front_left": 430,
        "rear_left": 408,
        "rear": 197,
        "front_right": 3,
        "rear_right": 1,
    }
    assert {(r.height, r.width) for r in test} == {crop_size("car", 0.5)}
