"""Few-shot splits: reproducible, spread over pose space, saved and loaded."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from PIL import Image

from nvsm.data.format import SPLITS_DIR, Annotation, Dataset, DatasetError, DatasetWriter, Split, hash_tree
from nvsm.data.splits import fewshot_split, load_split, save_split
from nvsm.geometry import pose_error


def make_record(i: int, azimuth: float, elevation: float = 0.2, theta: float = 0.0) -> Annotation:
    return Annotation(
        id=f"img{i:04d}",
        image=f"images/img{i:04d}.png",
        category="car",
        azimuth=azimuth,
        elevation=elevation,
        theta=theta,
        distance=5.0,
        focal=3000.0,
        principal=[8.0, 8.0],
        bbox=[0.0, 0.0, 16.0, 16.0],
        height=16,
        width=16,
        instance=f"m{i % 5}",
        source="synthetic",
    )


def clustered_pool(n: int = 200, seed: int = 0) -> Split:
    """90% of the azimuths within 40 degrees of 0, the rest anywhere."""
    rng = np.random.default_rng(seed)
    n_far = n // 10
    az = np.concatenate([rng.uniform(-0.35, 0.35, n - n_far), rng.uniform(0, 2 * math.pi, n_far)]) % (2 * math.pi)
    el = rng.uniform(0.0, 0.4, n)
    recs = [make_record(i, float(a), float(e)) for i, (a, e) in enumerate(zip(az, el))]
    rng.shuffle(recs)  # the file order must not matter
    return Split(root=None, category="car", name="train", records=recs)  # type: ignore[arg-type]


def azimuth_coverage(split: Split, ids: list[str], bins: int = 12) -> int:
    """How many of ``bins`` equal azimuth sectors the chosen images fall in."""
    by_id = split.by_id()
    return len({int(by_id[i].azimuth / (2 * math.pi) * bins) % bins for i in ids})


def test_reproducible_from_seed():
    pool = clustered_pool()
    for shots in (7, 20):
        a, b = fewshot_split(pool, shots, seed=1), fewshot_split(pool, shots, seed=1)
        assert a == b and len(a["ids"]) == shots and a["ids"] == sorted(a["ids"]) and len(set(a["ids"])) == shots
        assert a["method"] == ("fps" if shots <= 7 else "random")
        assert {k: a[k] for k in ("category", "split", "shots", "seed")} == {
            "category": "car",
            "split": "train",
            "shots": shots,
            "seed": 1,
        }
        assert fewshot_split(pool, shots, seed=2)["ids"] != a["ids"]
    # independent of the records' order
    shuffled = Split(pool.root, pool.category, pool.name, list(reversed(pool.records)))
    assert fewshot_split(shuffled, 7, seed=1) == fewshot_split(pool, 7, seed=1)


def test_fps_spreads_over_azimuth():
    pool = clustered_pool()
    fps = [azimuth_coverage(pool, fewshot_split(pool, 7, seed=s)["ids"]) for s in range(5)]
    rnd = [azimuth_coverage(pool, fewshot_split(pool, 7, seed=s, method="random")["ids"]) for s in range(20)]
    assert min(fps) >= 5 and min(fps) > np.mean(rnd) + 1.5, (fps, rnd)

    # FPS's picks are pairwise far apart in rotation: the smallest pairwise geodesic distance beats random's
    def min_pairwise(ids):
        by_id = pool.by_id()
        p = torch.tensor([by_id[i].pose for i in ids], dtype=torch.float64)
        e = pose_error(p[:, None].expand(-1, len(ids), -1), p[None].expand(len(ids), -1, -1))
        return float(e[~torch.eye(len(ids), dtype=torch.bool)].min())

    assert min_pairwise(fewshot_split(pool, 7, 0)["ids"]) > max(
        min_pairwise(fewshot_split(pool, 7, s, method="random")["ids"]) for s in range(10)
    )
    # explicit fps for a larger budget
    assert fewshot_split(pool, 20, 0, method="fps")["method"] == "fps"


def test_errors():
    pool = clustered_pool(10)
    with pytest.raises(ValueError, match="only 10 images"):
        fewshot_split(pool, 11, 0)
    with pytest.raises(ValueError, match="at least 1"):
        fewshot_split(pool, 0, 0)
    with pytest.raises(ValueError, match="method"):
        fewshot_split(pool, 3, 0, method="kmeans")
    assert len(fewshot_split(pool, 10, 0)["ids"]) == 10  # the whole pool is allowed
    # duplicate poses: FPS still returns distinct images
    same = Split(None, "car", "train", [make_record(i, 1.0) for i in range(5)])  # type: ignore[arg-type]
    assert len(set(fewshot_split(same, 5, 0)["ids"])) == 5


def test_save_load_round_trip(tmp_path):
    out = tmp_path / "ds"
    with DatasetWriter(out, source="synthetic") as w:
        for i in range(12):
            w.add(make_record(i, i * 0.5), Image.new("RGB", (16, 16)), split="train")
    ds = Dataset(out)
    content = ds.meta["content_sha256"]
    info = fewshot_split(ds.split("car", "train"), 7, seed=3)
    path = save_split(out, info)
    assert path == out / SPLITS_DIR / "car_train_shots7_seed3.json"
    assert load_split(path) == info
    assert json.loads(path.read_text())["ids"] == info["ids"]
    assert not [p for p in path.parent.iterdir() if p.name.startswith(".")]  # no temp file left
    assert hash_tree(out) == content  # split files are outside the content hash
    with pytest.raises(DatasetError, match="dataset.json"):
        save_split(tmp_path, info)
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(DatasetError, match="bad.json"):
        load_split(bad)
    bad.write_text(json.dumps({"ids": []}))
    with pytest.raises(DatasetError, match="lacks"):
        load_split(bad)
    with pytest.raises(DatasetError, match="not found"):
        load_split(tmp_path / "nope.json")
