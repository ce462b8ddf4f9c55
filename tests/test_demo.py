"""``nvsm demo``'s command line and report (nvsm.demo) from hand-made evaluations, EM log and
matching result: every figure is the one they hold. The whole (tiny) demo runs in ``test_nvsm.py``;
the report's provenance header in ``test_report.py``."""

from __future__ import annotations

import json
from pathlib import Path

from nvsm.demo import PROFILES, demo_command, write_report


def test_demo_command():
    """Moved here from test_report.py."""
    assert demo_command(Path("runs/demo"), Path("data/synth"), False, "car", 7, 0) == "nvsm demo"
    quick = demo_command(Path("runs/q"), Path("data/synth-quick"), True, "car", 7, 1)
    assert quick == "nvsm demo --quick --out runs/q --seed 1"
    assert (
        demo_command(Path("runs/demo"), Path("d"), False, "boat", 3, 0)
        == "nvsm demo --data d --shots 3 (category 'boat' from Python)"
    )


def test_demo_command_names_the_device_and_what_only_python_can_pass():
    cmd = demo_command(Path("runs/demo"), Path("data/synth-quick"), True, "car", 7, 0, PROFILES["quick"], "cuda")
    assert cmd == "nvsm demo --quick --device cuda (profile 'quick' from Python)"
    # --quick changes the default data folder: data/synth is then named
    assert (
        demo_command(Path("runs/demo"), Path("data/synth"), True, "car", 7, 0) == "nvsm demo --quick --data data/synth"
    )


def em_row(round_: int, acc: float | None, n: int, pool: int = 100) -> dict:
    return {
        "round": round_,
        "range_deg": 30.0 / round_,
        "features": "imagenet" if round_ == 1 else "trained",
        "n_pseudo": n,
        "pool": pool,
        "pseudo_acc_pi_6": acc,
        "pseudo_median_error_deg": None if acc is None else 10.0 * round_,
        "tau": 0.9 - 0.05 * round_,
    }


def by_level(l0: float, l1: float) -> dict:
    return {
        "by_occlusion": {
            "L0": {"acc_pi_6": l0, "acc_pi_18": l0 / 2, "median_error_deg": 20.0},
            "L1": {"acc_pi_6": l1, "acc_pi_18": 0.1, "median_error_deg": 40.0},
        }
    }


def test_report_tables_hold_the_evaluations_em_rounds_and_matching(tmp_path):
    out = tmp_path / "demo"
    (out / "nvsm").mkdir(parents=True)
    rows = [em_row(1, 0.8, 10), em_row(2, 0.5, 30), em_row(3, None, 5)]
    (out / "nvsm" / "em_log.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    mq = {
        "top": 3,
        "n_anchors": 20,
        "pool": 200,
        "offsets_deg": [-30.0, 0.0, 30.0],
        "curves": {"ImageNet features": [60.4, 40.0, 59.6]},
        "median_curves": {"ImageNet features": [30.0, 12.4, 28.0]},
    }
    res = {"NeMo": by_level(0.45, 0.3), "NVSM": by_level(0.6, 0.35)}
    text = write_report(out, res, mq, PROFILES["default"], tmp_path / "synth", 7, {"train": 5.0}).read_text()
    lines = text.splitlines()
    assert "| method | Acc@pi/6 L0 (%) | Acc@pi/6 L1 (%) | Acc@pi/18 L0 (%) | median error L0 (deg) |" in lines
    assert "| NeMo | 45.0 | 30.0 | 22.5 | 20.0 |" in lines and "| NVSM | 60.0 | 35.0 | 30.0 | 20.0 |" in lines
    assert "NVSM - NeMo at L0: **+15.0 points** of Acc@pi/6." in lines
    assert "| 1 | 30 | imagenet | 10 / 100 | 80.0 | 10.0 | 0.85 |" in lines
    assert "| 3 | 10 | trained | 5 / 100 | - | - | 0.75 |" in lines  # a round without labels to score it
    # pooled over the scored rounds' pseudo-labels: (0.8 * 10 + 0.5 * 30) / 40
    assert (
        "Pseudo-label accuracy over the rounds: 50.0% (worst round) to 80.0% (best), 57.5% over all pseudo-labels."
        in lines
    )
    assert "| features | -30 | +0 | +30 |" in lines
    assert (
        "| ImageNet features, mean | 60 | 40 | 60 |" in lines
        and "| ImageNet features, median | 30 | 12 | 28 |" in lines
    )
    assert "top-3 retrieved images" in text and "20 anchors" in text and "pool 200 test L0 images" in text


def test_run_demo_and_demo_command_take_their_defaults_from_demo_settings(monkeypatch):
    """run_demo's keyword defaults are nvsm.configs.demo.DemoSettings' (``None``: the class's default),
    and demo_command of the default settings, or of each default written out, is exactly `nvsm demo`."""
    import inspect

    import nvsm.demo as demo
    from nvsm.configs.demo import DemoSettings

    seen = []
    monkeypatch.setattr(demo, "_run_demo", lambda s, progress, profile: seen.append((s, progress, profile)))
    demo.run_demo()
    demo.run_demo(shots=3, data=Path("d"))
    assert seen == [(DemoSettings(), True, None), (DemoSettings(shots=3, data="d"), True, None)]
    names = {f for f in DemoSettings.__dataclass_fields__} & set(inspect.signature(demo.run_demo).parameters)
    assert names == {"out", "data", "quick", "category", "shots", "seed", "device"}
    assert all(inspect.signature(f).parameters[n].default is None for f in (demo.run_demo, demo_command) for n in names)
    s = DemoSettings()
    assert demo_command() == "nvsm demo"
    assert demo_command(s.out_dir, s.data_dir(), s.quick, s.category, s.shots, s.seed, None, s.device) == "nvsm demo"


def test_a_demo_without_data_builds_the_benchmark_for_the_default_profile_only(tmp_path, monkeypatch):
    """_ensure_data, for every demo profile of the registry and a test's tiny one: the whole rendered
    benchmark (nvsm data synth's) for `default`, a small set of the category for any other profile
    (it used to build the whole benchmark for every profile not named `quick`)."""
    import nvsm.demo as demo
    from nvsm.data.synth import SynthConfig
    from nvsm.experiments import get_experiment, list_experiments

    built = []
    monkeypatch.setattr(demo, "build_synth", lambda path, cfg, progress: built.append(cfg))
    quick = {k: v for k, v in vars(PROFILES["quick"]).items() if k != "name"}
    profiles = [get_experiment(k) for k in list_experiments("demo")] + [demo.DemoProfile("tiny", **quick)]
    assert [p.name for p in profiles] == ["default", "quick", "tiny"]
    for prof in profiles:
        assert demo._ensure_data(tmp_path / prof.name, prof, "car", False)["built"]
    small = SynthConfig(categories=("car",), n_train=PROFILES["quick"].data_train, n_test=PROFILES["quick"].data_test)
    assert built == [SynthConfig(), small, small]
