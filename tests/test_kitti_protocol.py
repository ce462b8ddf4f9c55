"""The KITTI few-shot protocol runner: its scores (known answers) and the pipeline on a tiny
procedural dataset with tiny random models (the pipeline, not the numbers)."""

from __future__ import annotations

import dataclasses
import json
import math

import pytest

from common import tiny_train_kwargs
from nvsm.data.format import Dataset, DatasetWriter
from nvsm.kitti_protocol import ProtocolProfile, binomial_se, kitti_scores, run_protocol, train_kitti7

TINY = ProtocolProfile(
    "tiny",
    nemo_steps=2,
    warmup_steps=1,
    rounds=1,
    steps_per_round=2,
    train_kwargs=tiny_train_kwargs(),
    nvsm_kwargs=dict(elevation_offsets_deg=(0.0,), refine_steps=2),
)


def test_kitti_scores_known_answers():
    errs = [(5.0, 0), (29.0, 0), (31.0, 0), (179.0, 0), (10.0, 1), (151.0, 2), (90.0, 1), (149.0, 2)]
    res = {"predictions": [{"error_deg": e, "occlusion_level": lv} for e, lv in errs] + [{"error_deg": None}]}
    s = kitti_scores(res)
    assert (s["n"], s["n_l0"]) == (8, 4)
    assert s["acc_pi_6_l0"] == 0.5 and s["acc_pi_6_all"] == 3 / 8
    assert s["wrong_way"] == 2 / 8  # 179 and 151; not 149
    assert s["median_deg"] == (31.0 + 90.0) / 2
    assert s["se_l0"] == pytest.approx(math.sqrt(0.25 / 4)) and s["se_all"] == pytest.approx(binomial_se(3 / 8, 8))
    assert binomial_se(0.0, 25) == 0.0 and binomial_se(0.5, 0) == 0.0
    # 25 cars at 50%: 10 points either way is one standard error
    assert binomial_se(0.5, 25) == pytest.approx(0.1)


@pytest.fixture(scope="module")
def tiny(tiny_data, tmp_path_factory):
    root = tmp_path_factory.mktemp("kp")
    real = tiny_data
    # "rendered labels" and more unlabelled images: copies with their own ids (the pipeline only)
    return (
        real,
        renamed(real, "train", root / "rendered", "extra-", 4),
        renamed(real, "test", root / "pool", "pool-", 2),
    )


def renamed(data, split: str, out, prefix: str, n: int):
    """The first ``n`` records of ``data``'s ``car/<split>`` as the ``train`` split of a new dataset, ids prefixed."""
    sp = Dataset(data).split("car", split)
    with DatasetWriter(out, source="synthetic", generator=Dataset(data).meta["generator"]) as w:
        for r in sp.records[:n]:
            w.add(dataclasses.replace(r, id=f"{prefix}{r.id}", mask=None), sp.load_image(r), split="train")
    return out


@pytest.mark.slow
def test_protocol_pipeline(tiny, tmp_path):
    real, rendered, pool = tiny
    report = run_protocol(
        real, tmp_path / "kp", shots=(3,), extra_labelled=[rendered], profile=TINY, progress=False, command="test"
    )
    text = report.read_text()
    summary = json.loads((tmp_path / "kp" / "summary.json").read_text())
    assert [(r["method"], r["shots"]) for r in summary["rows"]] == [("nemo", 3), ("nvsm", 3)]
    for r in summary["rows"]:
        ev = json.loads((tmp_path / "kp" / f"{r['method']}-shots3" / "eval_test.json").read_text())
        assert ev["n_images"] == 12 and ev["kitti_scores"]["n"] == r["n"] == 12  # 3 images x 4 levels
        assert f"| {r['method']} | 3 | {100 * r['acc_pi_6_l0']:.1f} ± " in text
    cfg = json.loads((tmp_path / "kp" / "nvsm-shots3" / "config.json").read_text())
    assert cfg["n_labelled"] == 3 + 4 and cfg["pool_size"] == 12 - 3 and cfg["unlabelled"]["split"] == "pool"
    # a second call reuses the runs and writes the same table
    assert (
        run_protocol(
            real, tmp_path / "kp", shots=(3,), extra_labelled=[rendered], profile=TINY, progress=False, command="test"
        ).read_text()
        == text
    )
    with pytest.raises(ValueError, match="made with"):  # the same folder with other settings is refused
        run_protocol(real, tmp_path / "kp", shots=(3,), profile=TINY, progress=False)
    with pytest.raises(ValueError, match="--methods"):
        run_protocol(real, tmp_path / "kp2", methods=("nope",), profile=TINY)


@pytest.mark.slow
def test_train_kitti7(tiny, tmp_path):
    real, rendered, pool = tiny
    run = train_kitti7(real, rendered, tmp_path / "nvsm-kitti7", pool=[str(pool)], profile=TINY, progress=False)
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["n_labelled"] == 7 + 4 and cfg["pool_size"] == (12 - 7) + 2
    assert json.loads((run / "eval_test.json").read_text())["kitti_scores"]["n"] == 12
