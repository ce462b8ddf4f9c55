"""NVSM with its labelled anchors from one dataset and the unlabelled pool from another (`--unlabelled`)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from common import tiny_train_config
from nvsm.cli import _shots, main
from nvsm.data.format import Dataset
from nvsm.data.photos import convert_photos
from nvsm.nvsm import NVSMConfig, train_nvsm
from nvsm.train import train

SCALE = 0.25


def photo_set(root, rows, out, scale=SCALE, **kw):
    rng = np.random.default_rng(0)
    for r in rows:
        a = rng.integers(0, 255, (60, 80, 3), dtype=np.uint8)
        (root / r["file"]).parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(a).save(root / r["file"])
    (root / "index.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    return convert_photos(root / "index.jsonl", root, out, scale=scale, progress=False, **kw)


@pytest.fixture(scope="module")
def labelled(tmp_path_factory):
    """A tiny labelled dataset: 6 'train' photos with full poses (azimuth 0, 60, ..., 300 degrees)."""
    tmp = tmp_path_factory.mktemp("pool")
    rows = [{"file": f"s{i}.jpg", "azimuth_deg": 60 * i, "elevation_deg": 10, "theta_deg": 0} for i in range(6)]
    return photo_set(tmp / "src", rows, tmp / "labelled", split_name="train")


ROWS = [{"file": f"u{i}.jpg"} for i in range(4)] + [
    {"file": "v0.jpg", "viewpoint": "front"},
    {"file": "v1.jpg", "viewpoint": "rear_left"},
    {"file": "v2.jpg", "viewpoint": "rear"},
]


def tcfg(data, **kw):
    return tiny_train_config(data, **{"method": "nvsm", "shots": None, **kw})


NCFG = dict(rounds=1, steps_per_round=2, elevation_offsets_deg=(0.0,), min_pseudo=1)


def test_pool_from_photos_all_anchors(labelled, tmp_path):
    photos = photo_set(tmp_path / "ph", ROWS, tmp_path / "photos", split_name="pool")
    run = train_nvsm(
        tcfg(labelled), NVSMConfig(**NCFG), tmp_path / "run", progress=False, unlabelled=photos, unlabelled_split="pool"
    )
    conf = json.loads((run / "config.json").read_text())
    assert conf["n_labelled"] == 6 and len(conf["anchors"]) == 6  # --shots all: every labelled training record
    assert conf["pool_size"] == 7 and conf["unlabelled"] == {
        "data": str(photos),
        "split": "pool",
        "labels": {"none": 4, "viewpoint": 3},
    }
    row = json.loads((run / "em_log.jsonl").read_text().splitlines()[0])
    assert row["pool"] == 7 and row["n_pseudo"] >= 1
    # the pool has no pose: no pose accuracy; coarse records give a diagnostic only
    assert (
        row["pseudo_acc_pi_6"] is None
        and row["pseudo_median_error_deg"] is None
        and row["best_match_acc_pi_6_all"] is None
    )
    assert "pseudo_coarse_n" in row
    pl = json.loads((run / "rounds" / "round_01.json").read_text())["pseudo_labels"]
    assert {p["id"] for p in pl} <= {r["file"][:-4] for r in ROWS} and all(p["error_deg"] is None for p in pl)
    n_vp = sum(p["id"].startswith("v") for p in pl)
    assert row["pseudo_coarse_n"] == n_vp
    # resuming with another pool is refused
    other = photo_set(tmp_path / "ph_other", ROWS[:5], tmp_path / "other", split_name="pool")
    with pytest.raises(ValueError, match="different configuration"):
        train_nvsm(tcfg(labelled), NVSMConfig(**NCFG), run, progress=False, unlabelled=other, unlabelled_split="pool")


def test_pool_checks(labelled, tmp_path):
    # the labelled split itself as --unlabelled: the anchors are left out of the pool
    run = train_nvsm(
        tcfg(labelled, shots=3), NVSMConfig(**NCFG), tmp_path / "same", progress=False, unlabelled=labelled
    )
    conf = json.loads((run / "config.json").read_text())
    assert conf["pool_size"] == 3 and not set(conf["anchors"]) & {
        p["id"] for p in json.loads((run / "rounds" / "round_01.json").read_text())["pseudo_labels"]
    }
    # crops of another scale are refused, naming the scale to use
    small = photo_set(tmp_path / "ph2", ROWS[:3], tmp_path / "small", scale=0.125)
    with pytest.raises(ValueError, match=r"crop scale 0.25 \(--scale\)"):
        train_nvsm(tcfg(labelled), NVSMConfig(**NCFG), tmp_path / "r1", progress=False, unlabelled=small)
    with pytest.raises(ValueError, match="no split car/'pool'"):
        train_nvsm(
            tcfg(labelled),
            NVSMConfig(**NCFG),
            tmp_path / "r2",
            progress=False,
            unlabelled=small,
            unlabelled_split="pool",
        )
    # ids that collide with the anchors' are refused
    anchor = Dataset(labelled).split("car", "train").records[0].id
    clash = photo_set(tmp_path / "ph3", [{"file": "a.jpg", "id": anchor}], tmp_path / "clash")
    with pytest.raises(ValueError, match="record ids"):
        train_nvsm(tcfg(labelled), NVSMConfig(**NCFG), tmp_path / "r3", progress=False, unlabelled=clash)
    # without a pool, --shots all leaves nothing unlabelled
    with pytest.raises(ValueError, match="--shots all with an --unlabelled pool"):
        train_nvsm(tcfg(labelled), NVSMConfig(**NCFG), tmp_path / "r4", progress=False)
    # records without a pose never serve as labels
    with pytest.raises(ValueError, match="carry no pose"):
        train(tcfg(clash, method="nemo", epochs=1), tmp_path / "r5", progress=False)


def test_cli_shots_and_unlabelled_flags(labelled, tmp_path):
    assert _shots("all") is None and _shots("7") == 7
    with pytest.raises(Exception, match="whole number or 'all'"):
        _shots("seven")
    assert (
        main(
            [
                "train",
                "--data",
                str(labelled),
                "--category",
                "car",
                "--out",
                str(tmp_path / "n"),
                "--unlabelled",
                str(labelled),
            ]
        )
        == 2
    )
