"""Few-shot protocol datasets: the labelled, pool and test splits are disjoint, hold the right counts,
and the sources' crop scales and ids are checked (tiny written datasets; the real KITTI cars when
``$NVSM_SHARED`` / ``/work/data`` have them)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from PIL import Image

from common import shared_data
from nvsm.cli import main
from nvsm.data.format import Annotation, Dataset, DatasetError, DatasetWriter
from nvsm.data.kitti import convert_kitti
from nvsm.data.protocol import POOL_SPLIT, parse_source, protocol_dataset
from nvsm.data.splits import load_split


def record(rid: str, azimuth: float, size: int = 16, focal: float = 1500.0, source: str = "kitti") -> Annotation:
    return Annotation(
        id=rid,
        image="",
        category="car",
        azimuth=azimuth,
        elevation=0.1,
        theta=0.0,
        distance=5.0,
        focal=focal,
        principal=[size / 2, size / 2],
        bbox=[0.0, 0.0, float(size), float(size)],
        height=size,
        width=size,
        instance=rid,
        source=source,
    )


def write(out: Path, splits: dict[str, int], prefix: str, size: int = 16, focal: float = 1500.0, cuboid=None) -> Path:
    """A dataset with ``splits[name]`` records per split, ids ``<prefix><split>_<k>``, azimuths spread."""
    gen = {"cuboid_ranges": {"car": cuboid}} if cuboid else {}
    with DatasetWriter(out, source="kitti", generator=gen) as w:
        for name, n in splits.items():
            for k in range(n):
                rec = record(f"{prefix}{name}_{k:03d}", 2 * math.pi * k / n, size, focal)
                w.add(rec, Image.new("RGB", (size, size), (k % 255, 40, 90)), split=name)
    return out


@pytest.fixture(scope="module")
def sources(tmp_path_factory):
    root = tmp_path_factory.mktemp("protocol")
    real = write(root / "real", {"train": 64, "test": 25}, "r")
    cub = [[-0.2, 0.2], [-0.5, 0.5], [-0.15, 0.15]]
    rendered = write(root / "rendered", {"train": 10, "test": 3}, "s", cuboid=cub)
    photos = write(root / "photos", {"train": 5}, "p")
    return root, real, rendered, photos, cub


def ids(ds: Dataset, split: str) -> set[str]:
    return {r.id for r in ds.split("car", split).records}


@pytest.mark.parametrize("shots", [7, 20, 50])
def test_splits_disjoint_with_counts(sources, shots):
    root, real, rendered, photos, cub = sources
    out = protocol_dataset(
        real, root / f"p{shots}", "car", shots, seed=1, extra_labelled=[rendered], extra_unlabelled=[f"{photos}:train"]
    )
    ds = Dataset(out)
    info = load_split(out / "fewshot" / f"car_train_shots{shots}_seed1.json")
    lab = set(info["ids"])
    real_train, real_test = ids(Dataset(real), "train"), ids(Dataset(real), "test")
    assert len(lab) == shots and lab <= real_train
    # labelled: the few real ones and every rendered training label (not the rendered test)
    assert ids(ds, "train") == lab | ids(Dataset(rendered), "train")
    # pool: the rest of the real training cars, then the photos; never a labelled or a test car
    assert ids(ds, POOL_SPLIT) == (real_train - lab) | ids(Dataset(photos), "train")
    assert ids(ds, "test") == real_test
    assert not ids(ds, POOL_SPLIT) & (lab | real_test) and not ids(ds, "train") & real_test
    pool = ds.split("car", POOL_SPLIT).records
    assert {r.label for r in pool if r.id.startswith("p")} == {"none"}  # extra pool: labels dropped
    assert ds.meta["generator"]["cuboid_ranges"] == {"car": cub}  # the rendered models' cuboid
    assert ds.meta["generator"]["labelled_ids"] == info["ids"]


def test_same_split_as_nvsm_data_split(sources, tmp_path):
    """The labelled cars are those ``nvsm data split`` draws (the project's split tool)."""
    root, real, *_ = sources
    protocol_dataset(real, tmp_path / "p", "car", 7, seed=0)
    copy = tmp_path / "real"
    write(copy, {"train": 64, "test": 25}, "r")
    assert main(["data", "split", "--data", str(copy), "--category", "car", "--shots", "7"]) == 0
    a = load_split(copy / "fewshot" / "car_train_shots7_seed0.json")
    b = load_split(tmp_path / "p" / "fewshot" / "car_train_shots7_seed0.json")
    assert a == b and a["method"] == "fps"


def test_refusals(sources, tmp_path):
    root, real, rendered, photos, _ = sources
    other_scale = write(tmp_path / "scale1", {"train": 3}, "q", size=32, focal=3000.0)
    with pytest.raises(DatasetError, match=r"scale1/car/train/annotations.jsonl.*same --scale"):
        protocol_dataset(real, tmp_path / "a", "car", 7, extra_labelled=[other_scale])
    with pytest.raises(DatasetError, match=r"--extra-unlabelled.*same --scale"):
        protocol_dataset(real, tmp_path / "a", "car", 7, extra_unlabelled=[str(other_scale)])
    clash = write(tmp_path / "clash", {"train": 2}, "r")  # ids rtrain_000, rtrain_001 again
    with pytest.raises(DatasetError, match="rtrain_000.*unique ids"):
        protocol_dataset(real, tmp_path / "a", "car", 7, extra_labelled=[clash])
    with pytest.raises(DatasetError, match="--shots.*only 64"):
        protocol_dataset(real, tmp_path / "a", "car", 65)
    with pytest.raises(DatasetError, match="--extra-unlabelled.*no split car/nope"):
        protocol_dataset(real, tmp_path / "a", "car", 7, extra_unlabelled=[f"{photos}:nope"])
    with pytest.raises(DatasetError, match="--extra-labelled.*not found"):
        protocol_dataset(real, tmp_path / "a", "car", 7, extra_labelled=[tmp_path / "missing"])
    assert not (tmp_path / "a").exists()  # nothing written by a refused call
    assert parse_source("/x/data:pool", "train") == ("/x/data", "pool")
    assert parse_source("/x/data", "train") == ("/x/data", "train")


def test_cli_protocol_dataset(sources, tmp_path, caplog):
    root, real, rendered, *_ = sources
    out = tmp_path / "cli"
    argv = ["data", "split", "--data", str(real), "--category", "car", "--shots", "20", "--out", str(out)]
    assert main(argv + ["--extra-labelled", str(rendered), "--no-progress"]) == 0
    assert len(ids(Dataset(out), "train")) == 30 and len(ids(Dataset(out), POOL_SPLIT)) == 44
    assert "| pool |" in (out / "CARD.md").read_text()
    assert main(argv) == 2  # exists: --overwrite
    assert "exists; pass --overwrite" in caplog.text
    assert (
        main(["data", "split", "--data", str(real), "--category", "car", "--shots", "7", "--extra-labelled", "x"]) == 2
    )


KITTI_DEV = shared_data("data", "kitti_dev")


@pytest.fixture(scope="module")
def kitti_cars(tmp_path_factory) -> Path:
    """The cars of the shared KITTI dev frames (``$NVSM_SHARED/data/kitti_dev``) that the KITTI protocol
    keeps (``nvsm data kitti --min-box-side 40 --max-truncation 0.3``, frame split seed 0: 89 cars, 64 of
    them in the training frames), converted here at a quarter of the crop scale: small crops to copy."""
    if KITTI_DEV is None or not (KITTI_DEV / "label_2").is_dir():
        pytest.skip("the KITTI dev frames are not here ($NVSM_SHARED/data/kitti_dev: image_2, label_2, calib)")
    out = tmp_path_factory.mktemp("kitti") / "cars"
    return convert_kitti(KITTI_DEV, out, scale=0.25, min_box_side=40, max_truncation=0.3, progress=False)


@pytest.mark.slow
def test_real_kitti_cars_protocol(kitti_cars, tmp_path):
    """On the 89 real cars: the labelled cars never come from a test frame, and the pool is the rest."""
    src = Dataset(kitti_cars)
    assert len(src.split("car", "train").records) == 64 and len(src.split("car", "test").records) == 25
    test_frames = set(src.meta["generator"]["frames"]["test"])
    for shots in (7, 20, 50):
        ds = Dataset(protocol_dataset(kitti_cars, tmp_path / f"k{shots}", "car", shots, progress=False))
        lab = ds.split("car", "train").records
        assert len(lab) == shots and not {r.id.split("_")[0] for r in lab} & test_frames
        assert len(ds.split("car", POOL_SPLIT).records) == 64 - shots
        assert {r.id.split("_")[0] for r in ds.split("car", "test").records} <= test_frames
        assert json.loads((tmp_path / f"k{shots}" / "dataset.json").read_text())["generator"]["shots"] == shots


def test_extra_pool_leaves_out_known_cars_and_refuses_held_out_ones(sources, tmp_path):
    """A second conversion of the same frames (looser filters) repeats the training cars' ids: those
    are left out of the pool; a held-out test car is refused."""
    root, real, *_ = sources
    loose = tmp_path / "loose"
    with DatasetWriter(loose, source="kitti") as w:
        for rid in ("rtrain_000", "rtrain_001", "rnew_000"):
            w.add(record(rid, 0.5), Image.new("RGB", (16, 16)), split="train")
        w.add(record("rtest_000", 0.5), Image.new("RGB", (16, 16)), split="test")
    ds = Dataset(protocol_dataset(real, tmp_path / "p", "car", 7, extra_unlabelled=[str(loose)], progress=False))
    lab = ids(ds, "train")
    assert ids(ds, POOL_SPLIT) == (ids(Dataset(real), "train") - lab) | {"rnew_000"}
    with pytest.raises(DatasetError, match="rtest_000.*held-out"):
        protocol_dataset(real, tmp_path / "q", "car", 7, extra_unlabelled=[f"{loose}:test"])


@pytest.mark.slow
def test_real_kitti_more_unlabelled_cars(kitti_cars, tmp_path):
    """The frames' other cars (looser filters, same frame split) join the pool; none of a test frame."""
    loose = convert_kitti(
        KITTI_DEV, tmp_path / "loose", scale=0.25, min_box_side=20, max_truncation=0.6, progress=False
    )
    ds = Dataset(protocol_dataset(kitti_cars, tmp_path / "p", "car", 7, extra_unlabelled=[str(loose)], progress=False))
    test_frames = set(Dataset(kitti_cars).meta["generator"]["frames"]["test"])
    pool = ds.split("car", POOL_SPLIT).records
    assert len(pool) == len(Dataset(loose).split("car", "train").records) - 7 > 64 - 7
    assert not {r.id.split("_")[0] for r in pool} & test_frames
