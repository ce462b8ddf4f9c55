"""The report of ``nvsm demo --real`` (nvsm.demo_real_report) from hand-made evaluations: every
figure in the tables is the one the evaluation holds (KITTI's recomputed here from its
predictions), the missing models and data are said, and the EM table counts pseudo-labels by view.
The report of a whole (tiny) demo is checked in ``test_demo_real.py``."""

from __future__ import annotations

import json
import math

from nvsm.demo_real_report import LABELS, convert_description, em_rounds_lines, write_report_real
from nvsm.experiments.demo_real import PROFILES

PROFILE = PROFILES["default"]


def rendered(l0: float, overall: float) -> dict:
    return {"by_occlusion": {"L0": {"acc_pi_6": l0}, "L1": {"acc_pi_6": 0.1}}, "overall": {"acc_pi_6": overall}}


def kitti(*cars: tuple[float | None, int]) -> dict:
    return {"predictions": [{"error_deg": e, "occlusion_level": lv} for e, lv in cars]}


def photos() -> dict:
    per_view = {"front": {"n": 4, "accuracy": 0.5}, "rear": {"n": 4, "accuracy": 0.25}}
    return {
        "coarse_viewpoint": {"accuracy": 0.375, "n": 8, "per_view": per_view, "front_back": 0.125, "left_right": 0.0}
    }


RESULTS = {
    "anchors": {"rendered": rendered(0.2, 0.15)},
    "nemo": {
        "rendered": rendered(0.5, 0.4),
        "unseen": {"by_occlusion": {"L0": {"acc_pi_6": 0.3}}},
        "photos": photos(),
        # held out: 10 and 170 degrees at level 0, 20 at level 1, one car without a prediction
        "kitti_test": kitti((10.0, 0), (170.0, 0), (20.0, 1), (None, 0)),
        "kitti_train": kitti((5.0, 0)),
    },
}
SOURCES = {
    "photos": "data/real-pool",
    "pool": "<shared>/photos/pool",
    "pool_convert": {"fill": 0.75},
    "eval_photos": "data/web",
    "kitti": None,
}


def test_the_tables_hold_the_evaluations_figures(tmp_path):
    path = write_report_real(
        tmp_path, RESULTS, PROFILE, tmp_path / "synth", SOURCES, {"a": 60.0, "b": 30.0}, "nvsm demo --real"
    )
    lines = path.read_text().splitlines()
    assert path == tmp_path / "report.md"
    assert lines[0] == "# nvsm demo --real (default profile)" and lines[2] == "- Command: `nvsm demo --real`"
    se_l0, se_both = math.sqrt(0.5 * 0.5 / 2), math.sqrt(2 / 3 * 1 / 3 / 3)
    nemo = (
        f"| {LABELS['nemo']} | 50.0 | 40.0 | 30.0 | 37.5 (n=8) | 50.0 ± {100 * se_l0:.1f} (n=2) | 66.7 (n=3) | 20.0 | "
        f"33.3 | 66.7 ± {100 * se_both:.1f} (n=3) |"
    )
    assert nemo in lines
    assert f"| {LABELS['anchors']} | 20.0 | 15.0 | - | - | - | - | - | - | - |" in lines
    assert f"| {LABELS['nemo']} | 50.0 | 25.0 | 12.5 | 0.0 |" in lines  # per view, front/back, left/right
    assert "| model | front (n=4) | rear (n=4) | front/back | left/right |" in lines
    assert (
        "- Real photos (unlabelled pool, `train`): `data/real-pool`, converted from `<shared>/photos/pool` "
        "with fill 0.75" in lines
    )
    assert "- KITTI cars: not found (skipped)" in lines
    assert "- `<shared>`: the shared data folder (`$NVSM_SHARED`)" in lines
    assert "The real-pool model was not trained: no real photos were found (pass `--real-pool DIR`)." in lines
    assert "The KITTI-label model was not trained: no KITTI cars were found." in lines
    assert "Time: 1.5 minutes over all stages (the sum of the stage seconds below)." in lines
    assert not any("Still to come" in x for x in lines)


def test_a_running_demo_names_the_models_to_come_and_the_real_pool_rounds(tmp_path):
    (tmp_path / "nvsm").mkdir()
    row = {"round": 2, "pool": 40, "n_pseudo": 9, "tau": 0.75, "round_seconds": 61.4}
    (tmp_path / "nvsm" / "em_log.jsonl").write_text(json.dumps(row) + "\n")
    res = {**RESULTS, "nvsm": {"rendered": rendered(0.6, 0.5)}}
    text = write_report_real(
        tmp_path, res, PROFILE, tmp_path, {}, {}, "nvsm demo --real", pending=["nvsm-kitti7"]
    ).read_text()
    assert "Still to come (the demo writes this page after each model): nvsm-kitti7." in text
    assert "not trained" not in text
    assert "## The real-pool model's EM rounds" in text and "| 2 | 40 | 9 | 0.75 | 61 | - |" in text  # no rounds/ file


def test_em_rounds_table_counts_pseudo_labels_by_predicted_view(tmp_path):
    """One row per round of em_log.jsonl, with the round's pseudo-labels counted by the 8-bin view of
    their azimuth (radians; bins centred on 0, 45, ...). Moved here from test_demo_real.py."""
    assert em_rounds_lines(tmp_path) == []  # no log: no table
    row = {"round": 1, "pool": 10, "n_pseudo": 3, "tau": 0.9, "round_seconds": 12.3}
    (tmp_path / "em_log.jsonl").write_text(json.dumps(row) + "\n")
    (tmp_path / "rounds").mkdir()
    poses = [[0.1, 0, 0, 5], [6.2, 0, 0, 5], [3.1, 0, 0, 5]]  # front (5.7 deg), front (355 deg), rear
    (tmp_path / "rounds" / "round_01.json").write_text(json.dumps({"pseudo_labels": [{"pose": p} for p in poses]}))
    lines = em_rounds_lines(tmp_path)
    assert lines[2] == "| 1 | 10 | 3 | 0.90 | 12 | front 2, rear 1 |"
    assert convert_description({"aspect_for": {"web": 1.9}, "fill": 0.75}) == "aspect 1.9 for web, fill 0.75"
    assert convert_description({}) == "defaults"
