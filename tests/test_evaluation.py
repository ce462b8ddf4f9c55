"""An evaluation's table and crop check (nvsm.evaluation) on hand-made results and records: every
figure in the markdown is the result's, the coarse report follows, and records of another crop
scale are refused naming the fix. :func:`evaluate` itself runs on tiny models in ``test_api.py``,
``test_train.py`` and ``test_nvsm.py``."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from nvsm.evaluation import COARSE_TITLE, check_crops, metrics_markdown
from nvsm.metrics import coarse_viewpoint_metrics


def level(acc6: float, acc18: float, median: float, n: int, flips: float | None = None) -> dict:
    m = {"acc_pi_6": acc6, "acc_pi_18": acc18, "median_error_deg": median, "n": n}
    return m if flips is None else {**m, "misses_front_back": flips}


def test_the_table_holds_each_levels_figures_and_the_instances():
    result = {
        "overall": level(0.5, 0.25, 30.04, 8),
        "by_occlusion": {"L0": level(0.75, 0.5, 12.24, 4, 1.0), "L1": level(0.25, 0.0, 75.0, 4, 0.333)},
        "by_instance": {
            "a": {"L0": level(1.0, 0.5, 5.0, 3)},
            "b": {"L0": level(0.0, 0.0, 150.0, 1)},
            "c": {"L0": level(0.0, 0.0, 0.0, 0)},
        },
    }
    lines = metrics_markdown(result, "## car").splitlines()
    assert lines == [
        "## car",
        "| metric | L0 | L1 | all |",
        "|---|---|---|---|",
        "| Acc@pi/6 (%) | 75.0 | 25.0 | 50.0 |",
        "| Acc@pi/18 (%) | 50.0 | 0.0 | 25.0 |",
        "| median error (deg) | 12.2 | 75.0 | 30.0 |",
        "| images | 4 | 4 | 8 |",
        "| misses that are front/back flips (%) | 100 | 33 | |",
        "",
        "Acc@pi/6 at L0 per instance: a 100% (3), b 0% (1)",  # c has no image at L0
    ]


def test_coarse_labels_and_skipped_records_are_reported():
    coarse = coarse_viewpoint_metrics(np.radians([0.0, 180.0, 90.0]), ["front", "front", "left"])
    text = metrics_markdown({"coarse_viewpoint": coarse, "skipped_unlabelled": 2})
    assert text.startswith("(2 records without a label skipped.)\n\n" + COARSE_TITLE + "\n")
    assert "| images | " in text and text.endswith("\n")
    both = metrics_markdown(
        {"overall": level(1, 1, 1, 1), "by_occlusion": {"L0": level(1, 1, 1, 1)}, "coarse_viewpoint": coarse}
    )
    assert "| Acc@pi/6 (%) | 100.0 | 100.0 |" in both and both.index("| Acc@pi/6") < both.index(COARSE_TITLE)
    assert "front/back flips" not in both  # the levels carry no flip share


def test_records_of_another_crop_scale_are_refused_with_the_fix():
    model = SimpleNamespace(crop_size=(64, 168), focal=750.0)
    split = SimpleNamespace(root=Path("data/synth/car/test"))
    good = SimpleNamespace(id="r1", height=64, width=168, focal=750.0)
    check_crops(model, split, [good, good], "test split")
    big = SimpleNamespace(id="r2", height=256, width=672, focal=3000.0)
    message = (
        "data/synth/car/test: the test split's crops are 256x672 with focal 3000 (1 of 2 records, e.g. r2); "
        "the model's are 64x168 with focal 750: convert the data at crop scale 0.25 (--scale)"
    )
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        check_crops(model, split, [good, big], "test split")
    with pytest.raises(ValueError, match="focal 750.1"):  # the size alone is not enough
        check_crops(model, split, [SimpleNamespace(id="r3", height=64, width=168, focal=750.1)], "pool")
