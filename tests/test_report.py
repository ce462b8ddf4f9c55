"""The provenance header of results pages (nvsm.report) and the pages that carry it."""

import json

from nvsm.report import data_description, machine_description, provenance_lines


def test_machine_description():
    m = {"cpus": 2, "processor": "x86_64", "cuda": None, "torch": "2.14.1", "torch_threads": 1}
    assert machine_description(m) == "2 CPUs (x86_64), no GPU, torch 2.14.1"
    gpu = {"cpus": 16, "cuda": "NVIDIA H100", "torch": "2.15.0"}
    assert machine_description(gpu) == "16 CPUs, GPU NVIDIA H100, torch 2.15.0"
    assert machine_description({}) == "not recorded"


def test_data_description(tmp_path):
    meta = {"format": "nvsm-dataset", "version": 1, "source": "synthetic", "content_sha256": "ab" * 32}
    (tmp_path / "dataset.json").write_text(json.dumps(meta))
    assert data_description(tmp_path) == f"`{tmp_path}` (source synthetic, format v1, content sha256 `{'ab' * 8}...`)"
    assert data_description(tmp_path / "missing") == f"`{tmp_path / 'missing'}` (no readable dataset.json there now)"
    (tmp_path / "dataset.json").write_text("{not json")
    assert "no readable dataset.json" in data_description(tmp_path)


def test_provenance_lines_list_each_machine_once(tmp_path):
    a = {"cpus": 2, "processor": "x86_64", "cuda": None, "torch": "2.14.1", "torch_threads": 1}
    b = dict(a, torch_threads=2)  # same machine, another share of its threads
    c = dict(a, cpus=16, cuda="NVIDIA H100")
    lines = provenance_lines("nvsm bench --config small", tmp_path, [a, b, c])
    assert lines[0] == "- Command: `nvsm bench --config small`"
    assert lines[1].startswith(f"- Data: `{tmp_path}`")
    assert lines[2] == (
        "- Machine: 2 CPUs (x86_64), no GPU, torch 2.14.1; 16 CPUs (x86_64), GPU NVIDIA H100, torch 2.14.1"
    )
    assert lines[-1] == ""
    assert provenance_lines("x", tmp_path, [])[2] == "- Machine: not recorded"


def test_bench_tables_start_with_command_data_and_machine(tmp_path):
    from nvsm.bench import BenchConfig, write_tables

    data = tmp_path / "synth"
    data.mkdir()
    (data / "dataset.json").write_text(
        json.dumps(
            {"format": "nvsm-dataset", "version": 1, "source": "synthetic", "content_sha256": "0123456789abcdef" * 4}
        )
    )
    mach = {"cpus": 2, "processor": "x86_64", "cuda": None, "torch": "2.14.1", "torch_threads": 2}

    def run(method, acc):
        recs = [
            {
                "method": method,
                "category": "car",
                "shots": 7,
                "seed": 0,
                "occlusion_level": lv,
                "acc_pi_6": acc - 0.1 * lv,
                "acc_pi_18": 0.2,
                "median_error_deg": 12.0,
                "n": 200,
            }
            for lv in range(4)
        ]
        return {"status": "ok", "records": recs, "machine": mach, "seconds": 60.0}

    res = {"runs": {"nemo/car/shots7_seed0": run("nemo", 0.65), "nvsm/car/shots7_seed0": run("nvsm", 0.75)}}
    cfg = BenchConfig(name="small", data=str(data), methods=("nemo", "nvsm"), shots=(7,), out=str(tmp_path / "o"))
    (tmp_path / "o").mkdir()
    text = write_tables(res, tmp_path / "o", cfg).read_text()
    head = text.splitlines()
    assert head[0] == "# nvsm bench: small"
    assert head[2] == f"- Command: `nvsm bench --config small --out {tmp_path / 'o'}`"
    assert head[3] == f"- Data: `{data}` (source synthetic, format v1, content sha256 `0123456789abcdef...`)"
    assert head[4] == "- Machine: 2 CPUs (x86_64), no GPU, torch 2.14.1"
    assert "| NVSM | 75.0 | 20.0 | 12.0 |" in text and "| NeMo (+PL) | +10.0 +- 4.6 (1) |" in text


def test_demo_report_starts_with_command_data_and_machine(tmp_path):
    from nvsm.demo import PROFILES, write_report

    out = tmp_path / "demo"
    (out / "nvsm").mkdir(parents=True)
    row = {
        "round": 1,
        "range_deg": 10.0,
        "features": "imagenet",
        "n_pseudo": 124,
        "pool": 593,
        "pseudo_acc_pi_6": 0.871,
        "pseudo_median_error_deg": 8.6,
        "tau": 0.9,
    }
    (out / "nvsm" / "em_log.jsonl").write_text(json.dumps(row) + "\n")

    def result(acc):
        return {"by_occlusion": {"L0": {"acc_pi_6": acc, "acc_pi_18": 0.3, "median_error_deg": 11.2}}}

    mq = {"top": 3, "n_anchors": 20, "pool": 200, "offsets_deg": [0.0], "curves": {"ImageNet features": [56.0]}}
    res = {"NeMo": result(0.45), "NVSM": result(0.745)}
    text = write_report(out, res, mq, PROFILES["default"], tmp_path / "synth", 7, {}, "nvsm demo").read_text()
    head = text.splitlines()
    assert head[0] == "# nvsm demo (default profile)"
    assert head[2] == "- Command: `nvsm demo`"
    assert head[3] == f"- Data: `{tmp_path / 'synth'}` (no readable dataset.json there now)"
    assert head[4].startswith("- Machine: ") and "torch" in head[4]
    assert "NVSM - NeMo at L0: **+29.5 points** of Acc@pi/6." in text
    assert "| 1 | 10 | imagenet | 124 / 593 | 87.1 | 8.6 | 0.90 |" in text
