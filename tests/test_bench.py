"""nvsm bench on a tiny procedural dataset: every method end to end, skipping finished runs, a
failed run recorded, and bad configurations refused before anything trains."""

import json
import os
import time

import pytest
import torch
import yaml

from common import tiny_train_kwargs
from nvsm.bench import BenchConfig, run_bench, validate
from nvsm.cli import main


@pytest.fixture(scope="module")
def tiny_data(tiny_data_car_boat):
    """The bench's data: two categories (``gene`` pools them)."""
    return tiny_data_car_boat


def tiny_profile(data, out, **kw):
    d = dict(
        name="tiny",
        data=str(data),
        out=str(out),
        methods=["spec", "gene", "nemo", "nvsm"],
        categories=["car", "boat"],
        shots=[3],
        seeds=[0],
        train=tiny_train_kwargs(),
        nemo={"epochs": 1, "final_passes": 8},
        nvsm={"rounds": 1, "steps_per_round": 1, "elevation_offsets_deg": [0.0]},
        classifier={"steps": 2, "batch_size": 4, "pretrained": False},
    )
    d.update(kw)
    return d


def write(tmp_path, d):
    p = tmp_path / f"{d['name']}.yaml"
    p.write_text(yaml.safe_dump(d))
    return p


@pytest.mark.slow
def test_bench_end_to_end(tiny_data, tmp_path):
    out = tmp_path / "out"
    cfg = BenchConfig.load(str(write(tmp_path, tiny_profile(tiny_data, out))))
    res_path = run_bench(cfg, progress=False)
    res = json.loads(res_path.read_text())
    assert set(res["runs"]) == {
        "spec/car/shots3_seed0",
        "spec/boat/shots3_seed0",
        "gene/all/shots3_seed0",
        "nemo/car/shots3_seed0",
        "nemo/boat/shots3_seed0",
        "nvsm/car/shots3_seed0",
        "nvsm/boat/shots3_seed0",
    }
    assert all(r["status"] == "ok" for r in res["runs"].values()), {k: r["error"] for k, r in res["runs"].items()}
    recs = [r for run in res["runs"].values() for r in run["records"]]
    assert {r["occlusion_level"] for r in recs} == {0, 1, 2, 3}
    assert {(r["method"], r["category"]) for r in recs} >= {("gene", "car"), ("gene", "boat"), ("nvsm", "boat")}
    for r in recs:
        # 3 test images per level: an accuracy is a count of hits over 3, and a 10-degree hit is a 30-degree hit
        assert r["n"] == 3 and r["train_seconds"] > 0
        for k in ("acc_pi_6", "acc_pi_18"):
            assert r[k] * 3 == pytest.approx(round(r[k] * 3))
        assert r["acc_pi_18"] <= r["acc_pi_6"]
    # the render-and-compare runs' records are the metrics of the predictions in their eval_test.json
    for key in ("nemo/car/shots3_seed0", "nvsm/boat/shots3_seed0"):
        preds = json.loads((out / "runs" / key / "eval_test.json").read_text())["predictions"]
        for r in res["runs"][key]["records"]:
            err = [p["error_deg"] for p in preds if p["occlusion_level"] == r["occlusion_level"]]
            assert len(err) == 3 and r["acc_pi_6"] == pytest.approx(sum(e < 30.0 for e in err) / 3)
            assert r["acc_pi_18"] == pytest.approx(sum(e < 10.0 for e in err) / 3)
            assert r["median_error_deg"] == pytest.approx(sorted(err)[1])
    tables = (out / "tables.md").read_text()
    assert "Table 1" in tables and "| NVSM |" in tables and "Table 2" in tables
    assert "side by side" not in tables  # one run after the other (whatever this process's thread count)
    assert {r["placement"]["executor"] for r in res["runs"].values()} == {"in-process"}
    assert (
        "## NVSM minus each baseline" in tables
        and "| NeMo (+PL) | " in tables.split("## NVSM minus")[1].split("## Table 2")[0]
    )
    assert (out / "accuracy_vs_labels.png").exists() and (out / "accuracy_vs_occlusion.png").exists()
    # Gene, one classifier over the two categories, trains the steps of the two Spec classifiers together
    assert res["runs"]["spec/car/shots3_seed0"]["resolved"]["classifier"]["steps"] == 2
    assert res["runs"]["gene/all/shots3_seed0"]["resolved"]["classifier"]["steps"] == 4
    for stage in ("stage1/", ""):
        last = json.loads(
            (out / "runs" / "gene" / "all" / "shots3_seed0" / f"{stage}log.jsonl").read_text().splitlines()[-1]
        )
        assert last["step"] == 4
    # a re-run skips what is finished
    before = res_path.read_text()
    run_bench(cfg, progress=False)
    assert json.loads(res_path.read_text())["runs"] == json.loads(before)["runs"]


def test_bench_failed_run_is_recorded(tiny_data, tmp_path):
    # NVSM cannot run with a bad round count: that run fails, the classifier run goes on
    d = tiny_profile(
        tiny_data,
        tmp_path / "o",
        methods=["spec", "nvsm"],
        categories=["car"],
        nvsm={"rounds": 1, "steps_per_round": 1, "tau_min": 5.0},
    )
    with pytest.raises(ValueError, match="tau_min"):  # caught by the validation, before training
        validate(BenchConfig.load(str(write(tmp_path, d))))
    d["nvsm"] = {"rounds": 1, "steps_per_round": 1, "elevation_offsets_deg": [0.0], "region": "object"}
    d["train"] = tiny_train_kwargs(device="no-such-device")
    res = json.loads(run_bench(BenchConfig.load(str(write(tmp_path, d))), progress=False).read_text())
    assert res["runs"]["spec/car/shots3_seed0"]["status"] == "ok"
    assert res["runs"]["nvsm/car/shots3_seed0"]["status"] == "failed" and res["runs"]["nvsm/car/shots3_seed0"]["error"]
    assert "Failed runs (1)" in (tmp_path / "o" / "tables.md").read_text()


def test_bench_bad_config(tiny_data, tmp_path, monkeypatch):
    for kw, msg in (
        (dict(methods=["spec", "magic"]), "unknown"),
        (dict(categories=["car", "zeppelin"]), "zeppelin"),
        (dict(shots=[50]), "no unlabelled pool"),
        (dict(shots=[0]), "positive"),
        (dict(classifier={"stepz": 1}), "classifier"),
    ):
        d = tiny_profile(tiny_data, tmp_path / "x", name="bad", **kw)
        with pytest.raises(ValueError, match=msg):
            validate(BenchConfig.load(str(write(tmp_path, d))))
    with pytest.raises(ValueError, match="unknown keys"):
        BenchConfig.load(str(write(tmp_path, {"name": "bad2", "mehtods": ["spec"]})))
    # ImageNet weights that do not load are found before any run, not in each run
    import nvsm.backbones

    built = []

    def no_weights(name, dim=128, pretrained=True):
        built.append(name)
        raise RuntimeError(f"could not load the ImageNet weights of the {name!r} backbone")

    monkeypatch.setattr(nvsm.backbones, "build_backbone", no_weights)
    validate(
        BenchConfig.load(str(write(tmp_path, tiny_profile(tiny_data, tmp_path / "x", name="w"))))
    )  # pretrained: false
    assert built == []
    d = tiny_profile(
        tiny_data,
        tmp_path / "x",
        name="w",
        backbone="resnet50",
        methods=["spec"],
        classifier={"steps": 2, "pretrained": True},
    )
    with pytest.raises(ValueError, match="backbone: could not load the ImageNet weights of the 'resnet50'"):
        validate(BenchConfig.load(str(write(tmp_path, d))))
    assert built == ["resnet50"]
    # a dataset folder that is not there: how to convert or build one
    d = tiny_profile(tmp_path / "no-data", tmp_path / "x", name="nodata")
    with pytest.raises(ValueError, match="nvsm data kitti --root"):
        validate(BenchConfig.load(str(write(tmp_path, d))))
    # a results file from another version is refused, and left as it was
    out = tmp_path / "old"
    out.mkdir()
    (out / "results.json").write_text(json.dumps({"format": 0, "runs": {}}))
    d = tiny_profile(tiny_data, out, name="old")
    assert main(["bench", "--config", str(write(tmp_path, d)), "--no-progress"]) == 2
    assert json.loads((out / "results.json").read_text()) == {"format": 0, "runs": {}}
    # finished runs made with other settings are not mixed with new ones: refused before training
    from dataclasses import asdict

    from nvsm.bench import RESULTS_FORMAT

    out = tmp_path / "changed"
    out.mkdir()
    old = {
        "format": RESULTS_FORMAT,
        "runs": {k: {"status": "ok", "records": []} for k in ("spec/car/shots3_seed0", "nvsm/car/shots3_seed0")},
    }
    (out / "results.json").write_text(json.dumps(old))
    d = tiny_profile(tiny_data, out, name="changed")
    (out / "config.json").write_text(json.dumps(asdict(BenchConfig.load(str(write(tmp_path, d))))))
    validate(
        BenchConfig.load(str(write(tmp_path, {**d, "seeds": [0, 1], "parallel": 2})))
    )  # more runs, other processes: fine
    validate(
        BenchConfig.load(str(write(tmp_path, {**d, "nemo": {"epochs": 2, "final_passes": 8}})))
    )  # no finished NeMo run
    for change, run in (
        (dict(nvsm={**d["nvsm"], "imagenet_strides": [16, 32]}), "nvsm/car"),
        (dict(classifier={**d["classifier"], "steps": 3}), "spec/car"),
    ):
        with pytest.raises(ValueError, match=f"{run}.*other settings"):
            validate(BenchConfig.load(str(write(tmp_path, {**d, **change}))))
    assert main(["bench", "--config", str(write(tmp_path, {**d, "tau": 0.8})), "--no-progress"]) == 2
    assert json.loads((out / "results.json").read_text()) == old


def test_bench_rerun_stale(tiny_data, tmp_path):
    d = tiny_profile(tiny_data, tmp_path / "o", methods=["nvsm"], categories=["car"])
    res = json.loads(run_bench(BenchConfig.load(str(write(tmp_path, d))), progress=False).read_text())
    first = res["runs"]["nvsm/car/shots3_seed0"]
    assert first["status"] == "ok" and first["settings"]["nvsm"]["steps_per_round"] == 1
    d["nvsm"] = {**d["nvsm"], "steps_per_round": 2}
    cfg = BenchConfig.load(str(write(tmp_path, d)))
    with pytest.raises(ValueError, match="--rerun-stale"):
        run_bench(cfg, progress=False)
    res = json.loads(run_bench(cfg, progress=False, rerun_stale=True).read_text())
    assert (
        res["runs"]["nvsm/car/shots3_seed0"]["status"] == "ok"
        and res["runs"]["nvsm/car/shots3_seed0"]["settings"]["nvsm"]["steps_per_round"] == 2
    )
    assert [s["key"] for s in res["superseded"]] == ["nvsm/car/shots3_seed0"] and res["superseded"][0][
        "records"
    ] == first["records"]
    assert (tmp_path / "o" / "runs" / "nvsm" / "car" / "shots3_seed0.superseded-1" / "config.json").exists()
    assert (
        json.loads((tmp_path / "o" / "runs" / "nvsm" / "car" / "shots3_seed0" / "config.json").read_text())["nvsm"][
            "steps_per_round"
        ]
        == 2
    )
    run_bench(cfg, progress=False)  # now consistent: nothing to re-run, no error
    # the same profile over another library default (as if NVSMConfig's had changed since): stale too
    path = tmp_path / "o" / "results.json"
    res = json.loads(path.read_text())
    assert res["runs"]["nvsm/car/shots3_seed0"]["resolved"]["nvsm"]["imagenet_strides"] == [8, 16]
    assert "device" not in res["runs"]["nvsm/car/shots3_seed0"]["resolved"]["train"]
    res["runs"]["nvsm/car/shots3_seed0"]["resolved"]["nvsm"]["imagenet_strides"] = [16, 32]
    path.write_text(json.dumps(res))
    with pytest.raises(ValueError, match="nvsm.imagenet_strides"):
        validate(cfg)
    # a setting the library gained since the run: at its default it changes nothing, else it is stale
    res["runs"]["nvsm/car/shots3_seed0"]["resolved"]["nvsm"]["imagenet_strides"] = [8, 16]
    del res["runs"]["nvsm/car/shots3_seed0"]["resolved"]["nvsm"]["warmup_steps"]
    path.write_text(json.dumps(res))
    validate(cfg)
    d["nvsm"] = {**d["nvsm"], "warmup_steps": 5}
    with pytest.raises(ValueError, match="'warmup_steps': 5"):
        validate(BenchConfig.load(str(write(tmp_path, d))))


def test_bench_rerun_named_runs(tiny_data, tmp_path):
    d = tiny_profile(tiny_data, tmp_path / "o", methods=["spec"], categories=["car"])
    p = str(write(tmp_path, d))
    with pytest.raises(ValueError, match="--rerun.*not finished"):  # nothing has run yet
        run_bench(BenchConfig.load(p), progress=False, rerun=("spec/car/shots3_seed0",))
    first = json.loads(run_bench(BenchConfig.load(p), progress=False).read_text())["runs"]["spec/car/shots3_seed0"]
    assert (
        main(["bench", "--config", p, "--no-progress", "--rerun", "spec/boat/shots3_seed0"]) == 2
    )  # not in the profile
    assert main(["bench", "--config", p, "--no-progress", "--rerun", "spec/car/shots3_seed0"]) == 0
    res = json.loads((tmp_path / "o" / "results.json").read_text())
    assert res["runs"]["spec/car/shots3_seed0"]["status"] == "ok"
    assert [(x["key"], x["why"]) for x in res["superseded"]] == [("spec/car/shots3_seed0", "asked to re-run (--rerun)")]
    assert res["superseded"][0]["records"] == first["records"]
    assert (
        tmp_path / "o" / "runs" / "spec" / "car" / "shots3_seed0.superseded-1" / "stage1" / "classifier.pt"
    ).exists()
    assert (tmp_path / "o" / "runs" / "spec" / "car" / "shots3_seed0" / "classifier.pt").exists()


@pytest.mark.slow
def test_bench_in_pieces(tiny_data, tmp_path):
    # seed-major order: one (seed, budget) block, every category and method, before the next
    from nvsm.bench import plan_jobs

    d = tiny_profile(
        tiny_data,
        tmp_path / "p",
        name="pieces",
        methods=["spec", "gene"],
        categories=["car", "boat"],
        shots=[3, 4],
        seeds=[0],
    )
    cfg = BenchConfig.load(str(write(tmp_path, d)))
    assert [j.key for j in plan_jobs(cfg)] == [
        "spec/car/shots3_seed0",
        "spec/boat/shots3_seed0",
        "gene/all/shots3_seed0",
        "spec/car/shots4_seed0",
        "spec/boat/shots4_seed0",
        "gene/all/shots4_seed0",
    ]
    # a tiny time limit: one run per call, the tables say they are partial and star the incomplete means
    res = json.loads(run_bench(cfg, progress=False, max_hours=1e-9).read_text())
    assert list(res["runs"]) == ["spec/car/shots3_seed0"]
    tables = (tmp_path / "p" / "tables.md").read_text()
    assert (
        "Partial: 1 of 6 runs" in tables
        and "spec/boat/shots3_seed0" in tables
        and "*" in tables.split("## Table 1")[1].split("## Per")[0]
    )
    assert main(["bench", "--config", str(write(tmp_path, d)), "--max-hours", "0", "--no-progress"]) == 2
    with pytest.raises(ValueError, match="max_hours"):
        run_bench(cfg, progress=False, max_hours=-1.0)
    # the next call continues where the last stopped
    res = json.loads(run_bench(cfg, progress=False, max_hours=1e-9).read_text())
    assert list(res["runs"]) == ["spec/car/shots3_seed0", "spec/boat/shots3_seed0"]
    for _ in range(2):  # then gene/all/shots3_seed0 and spec/car/shots4_seed0: Gene has no run at 4 labels yet
        run_bench(cfg, progress=False, max_hours=1e-9)
    tables = (tmp_path / "p" / "tables.md").read_text()
    assert "nan" not in tables and "| Gene (+PL) | 4 | - | - | - |" in tables


@pytest.mark.slow
def test_bench_parallel_in_pieces(tiny_data, tmp_path):
    # two runs at once, each in its own process: results saved as they come, the time limit holds
    d = tiny_profile(
        tiny_data,
        tmp_path / "par",
        name="par",
        methods=["spec"],
        categories=["car", "boat"],
        shots=[3, 4],
        seeds=[0],
        parallel=2,
    )
    cfg = BenchConfig.load(str(write(tmp_path, d)))
    res = json.loads(run_bench(cfg, progress=False, max_hours=1e-9).read_text())
    assert list(res["runs"]) == ["spec/car/shots3_seed0"]  # the limit passed once the first run started
    res = json.loads(run_bench(cfg, progress=False).read_text())
    assert sorted(res["runs"]) == sorted(
        ["spec/car/shots3_seed0", "spec/boat/shots3_seed0", "spec/car/shots4_seed0", "spec/boat/shots4_seed0"]
    )
    assert all(r["status"] == "ok" for r in res["runs"].values())
    # every run ran in a worker process with its share of this process's threads
    assert {r["machine"]["torch_threads"] for r in res["runs"].values()} == {max(1, torch.get_num_threads() // 2)}
    # the tables say the run times overlap (2 slots on this machine's CPUs), whatever the thread count
    assert "side by side" in (tmp_path / "par" / "tables.md").read_text()
    with pytest.raises(ValueError, match="parallel"):
        validate(BenchConfig.load(str(write(tmp_path, {**d, "parallel": 0}))))
    assert main(["bench", "--config", str(write(tmp_path, d)), "--parallel", "0", "--no-progress"]) == 2


def test_run_time_counts_interrupted_calls(tiny_data, tmp_path):
    from nvsm.bench import Job, RunClock, run_safely

    # the clock's file is rewritten while a run goes on, so a killed call leaves its time behind
    with RunClock(tmp_path / "c" / "elapsed.json", every=0.02) as clock:
        time.sleep(0.3)
        mid = json.loads(clock.path.read_text())["seconds"]
    assert 0.0 < mid <= clock.seconds()
    assert RunClock(clock.path).before == pytest.approx(clock.seconds(), abs=0.1)
    # a call that finds 100 s of an earlier, interrupted call counts them in the run's times
    cfg = BenchConfig.load(
        str(write(tmp_path, tiny_profile(tiny_data, tmp_path / "o", methods=["spec"], categories=["car"])))
    )
    job = Job("spec", "car", 3, 0)
    folder = cfg.out_dir / "runs" / job.key
    folder.mkdir(parents=True)
    (folder / "elapsed.json").write_text('{"seconds": 100.0}')
    out = run_safely(cfg, job, False)
    assert out["status"] == "ok" and 100.0 < out["seconds"] < 700.0
    assert out["records"] and all(100.0 < r["train_seconds"] <= out["seconds"] for r in out["records"])
    assert json.loads((folder / "elapsed.json").read_text())["seconds"] == pytest.approx(out["seconds"], abs=0.2)
    # a run that fails counts only its own call and leaves no clock behind
    bad = Job("spec", "zeppelin", 3, 0)
    (cfg.out_dir / "runs" / bad.key).mkdir(parents=True)
    (cfg.out_dir / "runs" / bad.key / "elapsed.json").write_text('{"seconds": 100.0}')
    out = run_safely(cfg, bad, False)
    assert out["status"] == "failed" and out["seconds"] < 100.0
    assert not (cfg.out_dir / "runs" / bad.key / "elapsed.json").exists()


def test_bench_one_call_per_folder(tiny_data, tmp_path):
    # a second call on a folder another running process holds is refused; a lock left behind is taken over
    import subprocess
    import sys

    cfg = BenchConfig.load(
        str(write(tmp_path, tiny_profile(tiny_data, tmp_path / "lk", methods=["spec"], categories=["car"])))
    )
    (tmp_path / "lk").mkdir()
    other = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        (tmp_path / "lk" / "bench.lock").write_text(f"{other.pid}\n")
        with pytest.raises(ValueError, match=f"another `nvsm bench` \\(process {other.pid}\\)"):
            run_bench(cfg, progress=False)
        assert not (tmp_path / "lk" / "results.json").exists()
    finally:
        other.kill()
        other.wait()
    res = json.loads(run_bench(cfg, progress=False).read_text())  # its process is gone: the lock is stale
    assert res["runs"]["spec/car/shots3_seed0"]["status"] == "ok"
    assert not (tmp_path / "lk" / "bench.lock").exists()  # released at the end


def test_nvsm_lead_over_shared_runs_only():
    from nvsm.bench import nvsm_lead

    def rec(m, c, acc, seed=0, n=100):
        return dict(method=m, category=c, seed=seed, shots=7, occlusion_level=0, acc_pi_6=acc, n=n)

    recs = [
        rec("nvsm", "car", 0.8),
        rec("nvsm", "boat", 0.5),
        rec("nemo", "car", 0.6),
        rec("spec", "boat", 0.5, seed=1),
    ]
    diff, se, pairs = nvsm_lead(recs, "nemo", 7)
    # boat has no NeMo run: the lead is car's alone, not NVSM's two-category mean minus NeMo's car
    assert pairs == 1 and diff == pytest.approx(0.2)
    assert se == pytest.approx((0.8 * 0.2 / 100 + 0.6 * 0.4 / 100) ** 0.5)
    assert nvsm_lead(recs, "spec", 7) is None  # no shared (category, seed)
    assert nvsm_lead(recs, "nemo", 20) is None
    recs += [rec("nemo", "boat", 0.3, n=400)]
    diff, se, pairs = nvsm_lead(recs, "nemo", 7)
    assert pairs == 2 and diff == pytest.approx(0.2)
    assert se == pytest.approx((0.8 * 0.2 / 100 + 0.6 * 0.4 / 100 + 0.5 * 0.5 / 100 + 0.3 * 0.7 / 400) ** 0.5 / 2)


def _comparable(run):
    """A run's records without the times (which differ between calls)."""
    drop = {"train_seconds", "inference_seconds_per_image"}
    return sorted(
        ({k: v for k, v in r.items() if k not in drop} for r in run["records"]),
        key=lambda r: (r["category"], r["occlusion_level"]),
    )


@pytest.mark.slow
def test_bench_over_devices(tiny_data, tmp_path):
    # two runs, one per (faked) GPU: each worker process sees only its own CUDA_VISIBLE_DEVICES, and the
    # results are those of the same runs one after another in this process (at the workers' thread count)
    d = tiny_profile(tiny_data, tmp_path / "dev", name="dev", methods=["spec"], categories=["car", "boat"])
    p = str(write(tmp_path, d))
    assert main(["bench", "--config", p, "--devices", "0,1", "--no-progress"]) == 0
    runs = json.loads((tmp_path / "dev" / "results.json").read_text())["runs"]
    assert sorted(runs) == ["spec/boat/shots3_seed0", "spec/car/shots3_seed0"]
    assert all(r["status"] == "ok" for r in runs.values()), {k: r["error"] for k, r in runs.items()}
    seen = {k: r["placement"] for k, r in runs.items()}
    assert {s["cuda_visible_devices"] for s in seen.values()} == {"0", "1"}
    assert all(s["cuda_visible_devices"] == str(s["device"]) and s["executor"] == "pool" for s in seen.values())
    assert len({s["pid"] for s in seen.values()}) == 2
    threads = torch.get_num_threads()
    torch.set_num_threads(max(1, threads // 2))
    cfg = BenchConfig.load(p)
    cfg.out = str(tmp_path / "serial")
    try:
        serial = json.loads(run_bench(cfg, progress=False).read_text())["runs"]
    finally:
        torch.set_num_threads(threads)
    assert all(r["placement"]["executor"] == "in-process" for r in serial.values())  # ran in this process
    for k in runs:
        assert _comparable(runs[k]) == _comparable(serial[k]) and runs[k]["records"]


@pytest.fixture
def prompt_lost_jobs(monkeypatch):
    """submitit waits up to 15 s (``Job._results_timeout_s``, for slow shared file systems) for the result
    file of a job that ended without one before it calls the job failed; the jobs here write it on this
    machine's disk before they end (the stand-in SLURM marks a job done once its script has ended), so
    there is nothing to wait for (submitit's own tests set it to 0 too)."""
    submitit = pytest.importorskip("submitit")
    monkeypatch.setattr(submitit.core.core.Job, "_results_timeout_s", 0)


@pytest.mark.slow
def test_bench_through_submitit_local(tiny_data, tmp_path, prompt_lost_jobs):
    # the runs as submitit jobs (its local executor: the cluster's code path without SLURM): a job that dies
    # without a result is the same failed-run record as a worker that died; a re-run runs it, then skips it
    pytest.importorskip("submitit")
    d = tiny_profile(
        tiny_data,
        tmp_path / "sub",
        name="sub",
        methods=["spec"],
        categories=["car"],
        executor="local",
        slurm={"setup": ["exit 3"]},  # the job's shell stops before the run starts
    )
    p = str(write(tmp_path, d))
    assert main(["bench", "--config", p, "--no-progress"]) == 0
    run = json.loads((tmp_path / "sub" / "results.json").read_text())["runs"]["spec/car/shots3_seed0"]
    assert run["status"] == "failed" and run["records"] == []
    assert f"local job {run['placement']['job_id']}" in run["error"] and run["placement"]["executor"] == "local"
    assert "Failed runs (1): spec/car/shots3_seed0" in (tmp_path / "sub" / "tables.md").read_text()
    del d["slurm"]
    p = str(write(tmp_path, d))
    assert main(["bench", "--config", p, "--devices", "3", "--no-progress"]) == 0  # the job pinned to (fake) GPU 3
    res_path = tmp_path / "sub" / "results.json"
    run = json.loads(res_path.read_text())["runs"]["spec/car/shots3_seed0"]
    assert run["status"] == "ok", run["error"]
    assert run["placement"]["executor"] == "local" and run["placement"]["pid"] != os.getpid()
    assert run["placement"]["cuda_visible_devices"] == "3" and run["placement"]["device"] == 3
    assert len(run["records"]) == 4 and (tmp_path / "sub" / "runs" / "spec" / "car" / "shots3_seed0").is_dir()
    job = run["placement"]["job_id"]
    assert (tmp_path / "sub" / "jobs" / f"{job}_0_result.pkl").exists()
    assert "Failed runs" not in (tmp_path / "sub" / "tables.md").read_text()
    before = res_path.read_text()
    jobs_before = sorted(p.name for p in (tmp_path / "sub" / "jobs").iterdir())
    assert main(["bench", "--config", p, "--no-progress"]) == 0  # finished: nothing is submitted
    assert res_path.read_text() == before
    assert sorted(p.name for p in (tmp_path / "sub" / "jobs").iterdir()) == jobs_before


def test_bench_launch_settings_refused(tiny_data, tmp_path, monkeypatch):
    # executor, devices and SLURM settings are checked before anything trains, each message naming the setting
    import sys

    from nvsm.bench import parse_devices, slots
    from nvsm.bench.launch import load_submitit

    def cfg(**kw):
        return BenchConfig.load(str(write(tmp_path, tiny_profile(tiny_data, tmp_path / "l", name="l", **kw))))

    monkeypatch.delenv("CUDA_VISIBLE_DEVICES", raising=False)
    for kw, msg in (
        (dict(executor="ray"), "executor: unknown 'ray'"),
        (dict(devices=[0, 0]), "devices: \\[0, 0\\] names a GPU twice"),
        (dict(devices=[-1]), "devices: expected GPU numbers"),
        (dict(devices=[0, 1], device="cuda:1"), "device must be plain 'cuda'"),
        (dict(devices=[0], executor="submitit"), "devices: .* with executor submitit"),
        (dict(slurm={"partiton": "gpu"}), "slurm: unknown settings \\['partiton'\\]"),
        (dict(slurm={"time": "4h"}), "slurm.time: expected int"),
        (dict(slurm={"max_jobs": 0}), "slurm.max_jobs: must be positive"),
    ):
        with pytest.raises(ValueError, match=msg):
            validate(cfg(**kw))
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="devices: \\[0\\] asked for, but this machine has 0 visible GPU"):
            validate(cfg(devices=[0], device="cuda"))
    monkeypatch.setenv("PATH", str(tmp_path / "no-slurm"))
    with pytest.raises(ValueError, match="no `sbatch` here"):
        validate(cfg(executor="submitit"))
    profile = str(write(tmp_path, tiny_profile(tiny_data, tmp_path / "l")))
    assert main(["bench", "--config", profile, "--devices", "0,x"]) == 2
    assert main(["bench", "--config", profile, "--slurm-partition", "gpu"]) == 2  # executor pool: not for SLURM
    assert not (tmp_path / "l" / "results.json").exists()
    with pytest.raises(ValueError, match="--devices: expected GPU numbers"):
        parse_devices(",")
    assert parse_devices("0, 2") == (0, 2)
    # devices: a slot per device (parallel per device), the worker's CUDA_VISIBLE_DEVICES mapped through ours
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "4,6,7")
    got = [(s.device, s.gpu) for s in slots(cfg(devices=[0, 2], device="cuda", parallel=2), 8)]
    assert got == [(0, "4"), (2, "7"), (0, "4"), (2, "7")]
    assert [s.gpu for s in slots(cfg(device="cuda"), 8)] == ["4", "6", "7"]  # default: every visible GPU
    assert [s.gpu for s in slots(cfg(parallel=3), 8)] == [None] * 3  # the CPU: parallel slots, nothing pinned
    assert len(slots(cfg(executor="submitit", slurm={"max_jobs": 2}), 8)) == 2
    assert len(slots(cfg(executor="submitit"), 8)) == 8  # SLURM schedules: every run queued at once
    # submitit missing: the message says how to install it
    monkeypatch.setitem(sys.modules, "submitit", None)
    with pytest.raises(ValueError, match="pip install 'nvsm\\[cluster\\]'"):
        load_submitit()


FAKE_SLURM = {
    # sbatch: keep the script, run it in the background as job N with SLURM's variables (the first job of a
    # FAKE_SLURM_LOSE_FIRST run is "lost": it never starts and sacct reports NODE_FAIL); print SLURM's answer
    "sbatch": """
import os, pathlib, subprocess, sys
state = pathlib.Path(os.environ["FAKE_SLURM"])
n = 1000 + len(list(state.glob("*.sh")))
script = (state / f"{n}.sh")
script.write_text(pathlib.Path(sys.argv[-1]).read_text())
if os.environ.get("FAKE_SLURM_LOSE_FIRST") and n == 1000:
    (state / f"{n}.state").write_text("NODE_FAIL")
else:
    env = dict(os.environ, SLURM_JOB_ID=str(n), SLURM_NTASKS="1", SLURM_JOB_NUM_NODES="1", SLURM_NODEID="0",
               SLURM_PROCID="0", SLURM_LOCALID="0", SLURM_JOB_NODELIST="fakenode")
    done = f'bash "$0"; if [ $? = 0 ]; then echo COMPLETED; else echo FAILED; fi > {state}/{n}.state'
    subprocess.Popen(["bash", "-c", done, str(script)], env=env, start_new_session=True,
                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
print(f"Submitted batch job {n}")
""",
    # srun: run the command with its --output / --error files (%j the job, %t the task)
    "srun": """
import os, subprocess, sys
args, files = sys.argv[1:], {}
while args[0].startswith("--"):
    opt = args.pop(0)
    if opt in ("--output", "--error"):
        files[opt] = args.pop(0).replace("%j", os.environ["SLURM_JOB_ID"]).replace("%t", "0")
with open(files["--output"], "a") as out, open(files.get("--error", files["--output"]), "a") as err:
    sys.exit(subprocess.call(args, stdout=out, stderr=err))
""",
    # sacct -o JobID,State,NodeList --parsable2 -j N ...: RUNNING until the job's script has ended
    "sacct": """
import os, pathlib, sys
state = pathlib.Path(os.environ["FAKE_SLURM"])
ids = [sys.argv[i + 1] for i, a in enumerate(sys.argv) if a == "-j"]
print("JobID|State|NodeList")
for j in ids:
    f = state / f"{j}.state"
    print(f"{j}|{f.read_text().strip() if f.exists() else 'RUNNING'}|fakenode")
""",
    "scancel": "import sys\n",
}


@pytest.fixture
def fake_slurm(tmp_path, monkeypatch):
    """A stand-in for SLURM's sbatch, srun, sacct and scancel on PATH (jobs run here, in the background);
    returns the folder where it keeps each job's script and state."""
    import sys

    state, bin_dir = tmp_path / "slurm-state", tmp_path / "slurm-bin"
    state.mkdir()
    bin_dir.mkdir()
    for name, body in FAKE_SLURM.items():
        (bin_dir / name).write_text(f"#!{sys.executable}\n{body}")
        (bin_dir / name).chmod(0o755)
    monkeypatch.setenv("PATH", f"{bin_dir}{os.pathsep}{os.environ['PATH']}")
    monkeypatch.setenv("FAKE_SLURM", str(state))
    return state


@pytest.mark.slow
def test_bench_through_slurm(tiny_data, tmp_path, fake_slurm, prompt_lost_jobs, monkeypatch):
    # --executor submitit against a stand-in SLURM: the job scripts carry the profile's and the command
    # line's settings, a run's job goes through sbatch/srun and comes back, a lost job is a failed run
    pytest.importorskip("submitit")
    import nvsm.bench.launch

    monkeypatch.setitem(nvsm.bench.launch.POLL_SECONDS, "submitit", 0.5)
    monkeypatch.setenv("FAKE_SLURM_LOSE_FIRST", "1")
    d = tiny_profile(
        tiny_data,
        tmp_path / "sl",
        name="sl",
        methods=["spec"],
        categories=["car", "boat"],
        slurm={"cpus_per_task": 1, "mem_gb": 2, "setup": ["export NVSM_FAKE_SETUP=1"]},
    )
    p = str(write(tmp_path, d))
    argv = ["bench", "--config", p, "--executor", "submitit", "--slurm-partition", "gpu-test", "--slurm-time", "240"]
    assert main([*argv, "--no-progress"]) == 0
    scripts = sorted(fake_slurm.glob("*.sh"))
    assert [s.stem for s in scripts] == ["1000", "1001"]
    for s, run in zip(scripts, ("car", "boat")):
        text = s.read_text()
        for line in ("--partition=gpu-test", "--time=240", "--cpus-per-task=1", "--mem=2GB", "--gpus-per-node=0"):
            assert f"#SBATCH {line}\n" in text, (line, text)
        assert f"#SBATCH --job-name=nvsm-spec-{run}-shots3_seed0\n" in text
        assert "export NVSM_FAKE_SETUP=1\n" in text and "srun --unbuffered" in text
    runs = json.loads((tmp_path / "sl" / "results.json").read_text())["runs"]
    lost, ran = runs["spec/car/shots3_seed0"], runs["spec/boat/shots3_seed0"]  # plan order: car is job 1000
    assert lost["status"] == "failed" and "submitit job 1000 (NODE_FAIL)" in lost["error"]
    assert lost["placement"] == {"executor": "submitit", "job_id": "1000", "log": lost["placement"]["log"], "slots": 2}
    assert ran["status"] == "ok" and len(ran["records"]) == 4, ran["error"]
    assert ran["placement"]["job_id"] == "1001" and ran["machine"]["torch_threads"] == 1  # cpus_per_task
    assert (tmp_path / "sl" / "runs" / "spec" / "boat" / "shots3_seed0" / "classifier.pt").exists()
