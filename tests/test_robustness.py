"""Issue 16: nvsm is safe with what others hand it.

Each case asserts the exit status, the message (it names the file or argument) and that nothing was
written or lost. Tiny procedural data and a tiny model: seconds each.
"""

from __future__ import annotations

import builtins
import hashlib
import importlib.util
import json
import logging
import math
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from PIL import Image

from common import tiny_train_config, tiny_train_kwargs
from nvsm.cli import main
from nvsm.data.format import Dataset, DatasetError, DatasetWriter
from nvsm.io import CheckpointError, FolderInUseError, WriteError, load_checkpoint, run_lock, save_checkpoint
from nvsm.model import PoseModel
from nvsm.train import TrainConfig, train

# ------------------------------------------------------------------------------------------ helpers


def snapshot(folder: Path) -> dict[str, str]:
    """Every file below ``folder`` (relative path -> SHA-256): what "nothing written or lost" compares."""
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def strict_json(text: str):
    """``text`` parsed as strict JSON: ``NaN``/``Infinity`` (which Python's reader accepts) fail."""

    def refuse(name: str):
        raise ValueError(f"not strict JSON: {name}")

    return json.loads(text, parse_constant=refuse)


def errors_of(caplog) -> list[logging.LogRecord]:
    return [r for r in caplog.records if r.levelno >= logging.ERROR]


def one_line_error(caplog, *needles: str) -> str:
    """The command's error: exactly one ERROR record, one line, no traceback, containing ``needles``."""
    errs = errors_of(caplog)
    assert len(errs) == 1, [r.getMessage() for r in errs]
    msg = errs[0].getMessage()
    assert "\n" not in msg and errs[0].exc_info is None, msg
    for n in needles:
        assert n in msg, (n, msg)
    return msg


class Payload:
    """A pickled object whose ``__reduce__`` creates ``marker`` when unpickled (what a hostile file does)."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (builtins.open, (self.marker, "w"))


def plant(path: Path, marker: Path, base: dict | None = None) -> None:
    """Write a checkpoint at ``path``: ``base`` (a real checkpoint's content) plus a payload."""
    torch.save({**(base or {}), "payload": Payload(marker)}, path)


@pytest.fixture(scope="module")
def data(tiny_data) -> Path:
    return tiny_data


@pytest.fixture(scope="module")
def run(data, tmp_path_factory) -> Path:
    """A finished tiny NeMo run (2 epochs)."""
    return train(tiny_train_config(data, epochs=2), tmp_path_factory.mktemp("rb") / "run", progress=False)


@pytest.fixture
def run_copy(run, tmp_path) -> Path:
    return Path(shutil.copytree(run, tmp_path / "run"))


@pytest.fixture
def data_copy(data, tmp_path) -> Path:
    return Path(shutil.copytree(data, tmp_path / "ds"))


def eval_args(run: Path, data: Path, *extra: str) -> list[str]:
    return [
        "eval",
        "--run",
        str(run),
        "--data",
        str(data),
        "--steps",
        "1",
        "--starts",
        "1",
        "--limit",
        "2",
        "--no-progress",
        *extra,
    ]


# ------------------------------------------------------------------- 1. no code runs from a checkpoint


def test_payload_is_real_when_loaded_unsafely(tmp_path):
    # the planted file does run code under a plain torch.load: the tests below test something real
    marker = tmp_path / "marker"
    plant(tmp_path / "evil.pt", marker)
    torch.load(tmp_path / "evil.pt", weights_only=False)
    assert marker.exists()


def test_payload_model_refused_by_every_loader(run_copy, data, tmp_path, caplog):
    from nvsm.baselines.classification import PoseClassifier

    marker = tmp_path / "marker"
    model_pt = run_copy / "model.pt"
    plant(model_pt, marker, load_checkpoint(model_pt))
    before = snapshot(run_copy)
    for loader in (
        lambda: PoseModel.load(model_pt),
        lambda: PoseModel.load(run_copy / "model.pt", method="nemo"),
        lambda: load_checkpoint(model_pt),
        lambda: PoseClassifier.load(model_pt),
    ):
        with pytest.raises(CheckpointError, match="refused") as exc:
            loader()
        assert str(model_pt) in str(exc.value) and "could run code" in str(exc.value)
        assert "add_safe_globals" not in str(exc.value)  # never the advice on how to let it run
    for argv in (
        eval_args(run_copy, data),
        ["predict", "--run", str(run_copy), str(data / "car/test/images" / os.listdir(data / "car/test/images")[0])],
    ):
        caplog.clear()
        assert main(argv) == 2, argv
        one_line_error(caplog, str(model_pt), "refused")
    assert not marker.exists()
    assert snapshot(run_copy) == before  # nothing written (no eval files), nothing lost


def test_payload_checkpoint_refused_on_resume(data, tmp_path, caplog):
    marker = tmp_path / "marker"
    out = tmp_path / "r"
    train(tiny_train_config(data, epochs=1), out, progress=False)
    ck = out / "checkpoint.pt"
    plant(ck, marker, load_checkpoint(ck))
    (out / "model.pt").unlink()  # an unfinished run: train resumes it
    before = snapshot(out)
    with pytest.raises(CheckpointError, match="refused"):
        train(tiny_train_config(data, epochs=2), out, progress=False)
    # the command, as someone handed the folder would run it (a planted file needs no config.json)
    (out / "config.json").unlink()
    before = snapshot(out)
    assert (
        main(["train", "--data", str(data), "--category", "car", "--out", str(out), "--epochs", "2", "--no-progress"])
        == 2
    )
    one_line_error(caplog, str(ck), "refused")
    assert not marker.exists() and snapshot(out) == before


def test_payload_refused_by_nvsm_resume(data, tmp_path):
    from nvsm.nvsm import NVSMConfig, train_nvsm

    marker = tmp_path / "marker"
    out = tmp_path / "nv"
    out.mkdir()
    plant(out / "checkpoint.pt", marker, {"round": 1})
    with pytest.raises(CheckpointError, match="checkpoint.pt"):
        train_nvsm(
            tiny_train_config(data, method="nvsm", shots=3),
            NVSMConfig(rounds=1, steps_per_round=1),
            out,
            progress=False,
        )
    assert not marker.exists()


def test_own_checkpoints_load_safely(run, data, tmp_path):
    # model.pt, checkpoint.pt, and a checkpoint whose settings hold a Path (TrainConfig.data given as one)
    for name in ("model.pt", "checkpoint.pt"):
        assert "state" in load_checkpoint(run / name)
    r = train(TrainConfig(data=data, **tiny_train_kwargs(category="car", epochs=1)), tmp_path / "p", progress=False)
    model, ck = PoseModel.load(r / "model.pt")
    assert Path(ck["train_config"]["data"]) == data


# ------------------------------------------------------------------------------------ 2. no path escapes


def _rewrite_record(ds: Path, field: str, value, line: int = 1) -> Path:
    ann = ds / "car/test/annotations.jsonl"
    rows = ann.read_text().splitlines()
    rec = json.loads(rows[line - 1])
    rec[field] = value
    rows[line - 1] = json.dumps(rec)
    ann.write_text("\n".join(rows) + "\n")
    return ann


@pytest.mark.parametrize("field", ["image", "mask"])
@pytest.mark.parametrize("kind", ["absolute", "dotdot", "symlink"])
def test_record_paths_cannot_escape(data_copy, run, tmp_path, field, kind, caplog):
    outside = tmp_path / "outside.png"
    Image.new("RGB", (8, 8)).save(outside)
    if kind == "absolute":
        value = str(outside)
    elif kind == "dotdot":
        value = "../../../outside.png"
        assert (data_copy / "car/test" / value).resolve() == outside.resolve()
    else:
        (data_copy / "car/test/images/link.png").symlink_to(outside)
        value = "images/link.png"
    ann = _rewrite_record(data_copy, field, value, line=2)
    rid = json.loads(ann.read_text().splitlines()[1])["id"]
    with pytest.raises(DatasetError) as exc:
        Dataset(data_copy).split("car", "test")
    msg = str(exc.value)
    assert f"{ann}:2" in msg and repr(rid) in msg and field in msg
    before = snapshot(run)
    assert main(eval_args(run, data_copy)) == 2
    one_line_error(caplog, f"{ann}:2", rid)
    assert snapshot(run) == before


def test_dataset_names_cannot_escape(data_copy):
    meta = json.loads((data_copy / "dataset.json").read_text())
    meta["categories"]["../../x"] = {"splits": {"train": {}}}
    (data_copy / "dataset.json").write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match="not a plain name"):
        Dataset(data_copy)


def test_writer_writes_only_inside_its_folder(tmp_path):
    from nvsm.data.format import Annotation

    def rec(**kw):
        d = dict(
            id="a",
            image="",
            category="car",
            azimuth=0.0,
            elevation=0.0,
            theta=0.0,
            distance=5.0,
            focal=750.0,
            principal=[4.0, 4.0],
            bbox=[0.0, 0.0, 8.0, 8.0],
            height=8,
            width=8,
            instance="i",
            source="procedural",
        )
        return Annotation(**{**d, **kw})

    for bad in (dict(id="../../evil"), dict(id="sub/evil"), dict(category=".."), dict(category="../x")):
        with pytest.raises(DatasetError, match="not a plain name"):
            with DatasetWriter(tmp_path / "out", source="procedural") as w:
                w.add(rec(**bad), Image.new("RGB", (8, 8)), split="train")
        with pytest.raises(DatasetError, match="not a plain name"):
            with DatasetWriter(tmp_path / "out", source="procedural") as w:
                w.add(rec(), Image.new("RGB", (8, 8)), split="../../t")
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # no dataset, no temporary folder, nothing outside


def _pascal3d_module():
    spec = importlib.util.spec_from_file_location("p3d_release", Path(__file__).parent / "data" / "test_pascal3d.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture
def release(tmp_path) -> Path:
    return _pascal3d_module().build_release(tmp_path / "work" / "PASCAL3D+_release1.1")


def test_pascal3d_image_set_entry_cannot_escape(release, tmp_path, caplog):
    p3d = _pascal3d_module()
    # a hostile release: the list names ../../../../outside/evil, whose .mat and JPEG exist there
    evil_dir = release.parent.parent / "outside"
    evil_dir.mkdir()
    name, (split, size, objs) = next(iter(p3d.IMAGES.items()))
    p3d.write_mat(evil_dir / "evil.mat", "evil", size, objs)
    p3d.paint_image(size, objs).save(evil_dir / "evil.JPEG")
    entry = "../../../../outside/evil"
    lst = release / "Image_sets/car_imagenet_train.txt"
    assert (release / "Annotations/car_imagenet" / f"{entry}.mat").resolve() == (evil_dir / "evil.mat").resolve()
    lst.write_text(lst.read_text() + entry + "\n")
    line = len(lst.read_text().splitlines())
    out = tmp_path / "work" / "sub" / "out"
    outside_before = snapshot(tmp_path)
    assert main(["data", "pascal3d", "--root", str(release), "--out", str(out), "--scale", "0.25"]) == 2
    one_line_error(caplog, f"{lst}:{line}", entry)
    assert snapshot(tmp_path) == outside_before and not out.exists()  # nothing written anywhere
    # with --on-error skip the entry is left out and the rest converted, all inside --out
    caplog.clear()
    assert (
        main(["data", "pascal3d", "--root", str(release), "--out", str(out), "--scale", "0.25", "--on-error", "skip"])
        == 0
    )
    new = set(snapshot(tmp_path)) - set(outside_before)
    assert new and all(p.startswith(str(out.relative_to(tmp_path))) for p in new), new
    assert not any("evil" in p for p in new)


def test_pascal3d_missing_annotation_is_one_line(release, tmp_path, caplog):
    mat = release / "Annotations/car_imagenet/n0001_b.mat"
    mat.unlink()
    assert main(["data", "pascal3d", "--root", str(release), "--out", str(tmp_path / "o"), "--scale", "0.25"]) == 2
    one_line_error(caplog, str(mat), "not found")
    assert not (tmp_path / "o").exists()


# ------------------------------------------------------------------------------ 3. one process per run


@pytest.fixture
def other_process():
    p = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    yield p
    p.kill()
    p.wait()


def test_busy_run_folder_is_refused(run_copy, data, other_process, caplog):
    (run_copy / "nvsm.lock").write_text(f"{other_process.pid}\n")
    before = snapshot(run_copy)
    assert (
        main(
            [
                "train",
                "--data",
                str(data),
                "--category",
                "car",
                "--out",
                str(run_copy),
                "--epochs",
                "3",
                "--no-progress",
            ]
        )
        == 2
    )
    one_line_error(caplog, str(run_copy), "in use", f"process {other_process.pid}")
    assert snapshot(run_copy) == before
    with pytest.raises(FolderInUseError, match=f"process {other_process.pid}"):
        train(tiny_train_config(data, epochs=3), run_copy, progress=False)
    with pytest.raises(FolderInUseError):
        from nvsm.nvsm import NVSMConfig, train_nvsm

        train_nvsm(
            tiny_train_config(data, method="nvsm", shots=3),
            NVSMConfig(rounds=1),
            run_copy,
            progress=False,
        )
    assert snapshot(run_copy) == before


def test_stale_lock_is_taken_over(run_copy, data):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (run_copy / "nvsm.lock").write_text(f"{dead.pid}\n")
    train(tiny_train_config(data, epochs=3), run_copy, progress=False)
    rows = [json.loads(x) for x in (run_copy / "log.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == [1, 2, 3] and not (run_copy / "nvsm.lock").exists()


def test_run_lock_between_processes(tmp_path):
    # a real second process trying to take the folder while this one holds it
    code = "import sys; from nvsm.io import run_lock\nwith run_lock(sys.argv[1]): pass"
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).parents[1] / "src")}
    with run_lock(tmp_path / "f") as lock:
        assert lock.read_text().split()[0] == str(os.getpid())
        r = subprocess.run([sys.executable, "-c", code, str(tmp_path / "f")], capture_output=True, text=True, env=env)
        assert r.returncode != 0 and f"in use by another `nvsm train` (process {os.getpid()})" in r.stderr
    assert not (tmp_path / "f").exists()  # made for the lock and left empty: removed
    r = subprocess.run([sys.executable, "-c", code, str(tmp_path / "f")], capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stderr


def test_a_lock_from_another_host_is_respected_and_one_from_this_host_names_it(tmp_path):
    # a cluster job on another node holds the folder: its pid cannot be checked from here
    folder = tmp_path / "run"
    folder.mkdir()
    (folder / "nvsm.lock").write_text("4242 - node-other-17\n")
    with pytest.raises(FolderInUseError, match="process 4242 on host node-other-17"):
        with run_lock(folder):
            pass
    assert (folder / "nvsm.lock").read_text() == "4242 - node-other-17\n"
    (folder / "nvsm.lock").unlink()
    with run_lock(folder) as lock:
        pid, _, host = lock.read_text().split()
        assert (pid, host) == (str(os.getpid()), socket.gethostname())


# ------------------------------------------------------------------- 4. arguments that make no sense


@pytest.mark.parametrize(
    "argv",
    [
        ["train", "--epochs", "0"],
        ["train", "--epochs", "-1"],
        ["train", "--batch-size", "0"],
        ["train", "--shots", "0"],
        ["eval", "--limit", "0"],
        ["eval", "--limit", "-5"],
        ["eval", "--starts", "0"],
        ["eval", "--steps", "-1"],
    ],
)
def test_nonsense_numbers_are_refused_before_work(argv, data, tmp_path, capsys):
    out = tmp_path / "o"
    base = {
        "train": ["--data", str(data), "--category", "car", "--out", str(out)],
        "eval": ["--run", str(out), "--data", str(data)],
    }[argv[0]]
    with pytest.raises(SystemExit) as exc:
        main([argv[0], *base, *argv[1:]])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert argv[1] in err and ("must be >= 0" if argv[1] == "--steps" else "must be >= 1") in err
    assert not out.exists()
    with pytest.raises(ValueError, match="epochs"):
        TrainConfig(data=str(data), category="car", epochs=0)


def test_out_that_is_a_file(run, data, tmp_path, caplog):
    f = tmp_path / "file.txt"
    f.write_text("keep me\n")
    assert (
        main(["train", "--data", str(data), "--category", "car", "--out", str(f), "--epochs", "1", "--no-progress"])
        == 2
    )
    one_line_error(caplog, str(f), "is a file")
    caplog.clear()
    assert main(eval_args(run, data, "--out", str(f))) == 2
    one_line_error(caplog, str(f), "is a file")
    assert f.read_text() == "keep me\n"


def test_unwritable_output_is_found_before_the_work(run_copy, data, tmp_path, monkeypatch, caplog):
    import tempfile

    import nvsm.api

    def never(*a, **kw):
        raise AssertionError("evaluated although the output cannot be written")

    monkeypatch.setattr(nvsm.api, "evaluate_model", never)  # what `nvsm eval` calls
    # a folder below a file can never be made
    (tmp_path / "f").write_text("x")
    assert main(eval_args(run_copy, data, "--out", str(tmp_path / "f" / "sub"))) == 2
    one_line_error(caplog, str(tmp_path / "f" / "sub"), "cannot write")
    # a read-only run folder (the default output): by permissions, or where the tests run as root (who may
    # write anyway) by a write that fails as it does on a read-only file system
    caplog.clear()
    before = snapshot(run_copy)
    if os.geteuid() == 0:
        real = tempfile.NamedTemporaryFile

        def read_only(*a, dir=None, **kw):
            if dir is not None and Path(dir) == run_copy:
                raise OSError(30, "Read-only file system")
            return real(*a, dir=dir, **kw)

        monkeypatch.setattr(tempfile, "NamedTemporaryFile", read_only)
    else:
        run_copy.chmod(0o555)
    try:
        assert main(eval_args(run_copy, data)) == 2
    finally:
        run_copy.chmod(0o755)
    one_line_error(caplog, str(run_copy), "cannot write", "--out")
    assert snapshot(run_copy) == before


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_cuda_without_cuda(run, data, tmp_path, caplog):
    assert main(eval_args(run, data, "--device", "cuda")) == 2
    one_line_error(caplog, "--device", "CUDA is not available")
    caplog.clear()
    out = tmp_path / "o"
    assert (
        main(
            ["train", "--data", str(data), "--category", "car", "--out", str(out), "--device", "cuda", "--no-progress"]
        )
        == 2
    )
    one_line_error(caplog, "CUDA is not available")
    assert not out.exists()


# ------------------------------------------------------------ 5. evaluation never dies on one bad image


def test_bad_images_are_failed_predictions(run_copy, data_copy, caplog):
    split = Dataset(data_copy).split("car", "test")
    recs = split.records[:4]
    split.image_path(recs[0]).write_bytes(b"not an image")
    full = split.image_path(recs[1]).read_bytes()
    split.image_path(recs[1]).write_bytes(full[: len(full) // 2])  # truncated
    Image.new("RGB", (50, 40)).save(split.image_path(recs[2]))  # another size than its record says
    bad = {r.id for r in recs[:3]}
    args = [
        "eval",
        "--run",
        str(run_copy),
        "--data",
        str(data_copy),
        "--steps",
        "1",
        "--limit",
        "4",
        "--no-progress",
        "--out",
        str(run_copy / "ev"),
    ]
    assert main(args) == 0
    res = strict_json(next((run_copy / "ev").glob("*.json")).read_text())  # a failed pose is null, not NaN
    assert res["n_images"] == 4 and bad <= set(res["failed"]) and set(res["unreadable"]) == bad
    assert "50x40" in res["unreadable"][recs[2].id] and str(split.image_path(recs[0])) in res["unreadable"][recs[0].id]
    by_id = {p["id"]: p for p in res["predictions"]}
    assert all(by_id[i]["error_deg"] == 90.0 and by_id[i]["confidence"] == 0.0 for i in bad)
    assert all(by_id[i]["pose"] is None for i in bad) and len(by_id[recs[3].id]["pose"]) == 4
    assert math.isfinite(by_id[recs[3].id]["error_deg"]) and recs[3].id not in res["failed"]
    assert res["overall"]["acc_pi_6"] <= 0.25  # the three count as misses


def test_empty_split_is_a_clear_error(run, data_copy, caplog):
    (data_copy / "car/test/annotations.jsonl").write_text("")
    assert main(eval_args(run, data_copy)) == 2
    one_line_error(caplog, "car/test", "no images")


# ------------------------------------------------------------------------------ 6. messages name the file


def test_truncated_checkpoint(run_copy, data, caplog):
    ck = run_copy / "checkpoint.pt"
    ck.write_bytes(ck.read_bytes()[:1000])
    (run_copy / "model.pt").unlink()
    with pytest.raises(CheckpointError, match="truncated"):
        train(tiny_train_config(data, epochs=3), run_copy, progress=False)
    (run_copy / "config.json").unlink()  # the command's default settings are not the tiny run's
    before = snapshot(run_copy)
    assert (
        main(
            [
                "train",
                "--data",
                str(data),
                "--category",
                "car",
                "--out",
                str(run_copy),
                "--epochs",
                "3",
                "--no-progress",
            ]
        )
        == 2
    )
    one_line_error(caplog, str(ck), "truncated")
    assert snapshot(run_copy) == before
    with pytest.raises(CheckpointError, match="truncated"):
        load_checkpoint(ck)
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(run_copy / "nothing.pt")


def test_truncated_model_with_and_without_verbose(run_copy, data, caplog):
    m = run_copy / "model.pt"
    m.write_bytes(m.read_bytes()[:5000])
    assert main(eval_args(run_copy, data)) == 2
    one_line_error(caplog, str(m), "truncated")
    caplog.clear()
    assert main(["-v", *eval_args(run_copy, data)]) == 2
    errs = errors_of(caplog)
    assert len(errs) == 1 and errs[0].exc_info is not None  # -v: with the traceback


def test_cli_errors_print_no_traceback(run_copy, data):
    # the real console: one line on stderr, exit 2
    m = run_copy / "model.pt"
    m.write_bytes(m.read_bytes()[:5000])
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).parents[1] / "src")}
    r = subprocess.run(
        [sys.executable, "-m", "nvsm.cli", *eval_args(run_copy, data)], capture_output=True, text=True, env=env
    )
    assert r.returncode == 2 and "Traceback" not in r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and str(m) in lines[0], r.stderr


def test_dataset_json_not_json(run, data_copy, caplog):
    (data_copy / "dataset.json").write_text("{ not json")
    assert main(eval_args(run, data_copy)) == 2
    one_line_error(caplog, str(data_copy / "dataset.json"), "not JSON")


def test_config_json_not_json(run_copy, data, caplog):
    (run_copy / "config.json").write_text("{ not json")
    assert main(["train", "--data", str(data), "--category", "car", "--out", str(run_copy), "--no-progress"]) == 2
    one_line_error(caplog, str(run_copy / "config.json"), "not JSON")


def test_failed_checkpoint_write(run_copy, data, monkeypatch, caplog):
    # a full disk: torch.save fails part-way with its C++ message (as it does on ENOSPC)
    real = torch.save

    def disk_full(obj, f, *a, **kw):
        f.write(b"PK\x03\x04 partial")
        raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 1344 vs 1232")

    ck = run_copy / "checkpoint.pt"
    good = ck.read_bytes()
    (run_copy / "model.pt").unlink()
    monkeypatch.setattr(torch, "save", disk_full)
    with pytest.raises(WriteError, match="checkpoint.pt"):
        save_checkpoint({"x": 1}, ck)
    with pytest.raises(WriteError) as exc:
        train(tiny_train_config(data, epochs=3), run_copy, progress=False)
    assert str(ck) in str(exc.value) and "free disk space" in str(exc.value) and "inline_container" in str(exc.value)
    # the command: one line, exit 2 (a fresh run folder, whose first checkpoint cannot be written)
    new = run_copy.parent / "new"
    assert (
        main(["train", "--data", str(data), "--category", "car", "--out", str(new), "--epochs", "1", "--no-progress"])
        == 2
    )
    one_line_error(caplog, str(new / "checkpoint.pt"), "free disk space")
    assert not [p.name for p in new.iterdir() if "tmp" in p.name]
    monkeypatch.setattr(torch, "save", real)
    assert ck.read_bytes() == good  # the previous checkpoint is kept
    assert not [p.name for p in run_copy.iterdir() if "tmp" in p.name]  # no temporary file left


# --------------------------------------------------------------------------------- 7. run logs stay true


def test_run_killed_before_first_checkpoint_starts_over(data, tmp_path, monkeypatch):
    import nvsm.train

    real, calls = nvsm.train.train_pass, []

    def die_in_epoch_2(*a, **kw):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt  # killed
        return real(*a, **kw)

    monkeypatch.setattr(nvsm.train, "train_pass", die_in_epoch_2)  # the first checkpoint comes after 30 s or at the end
    with pytest.raises(KeyboardInterrupt):
        train(tiny_train_config(data, epochs=3), tmp_path / "r", progress=False)
    assert (
        not (tmp_path / "r" / "checkpoint.pt").exists() and (tmp_path / "r" / "log.jsonl").read_text().count("\n") == 1
    )
    assert not (tmp_path / "r" / "nvsm.lock").exists()
    monkeypatch.setattr(nvsm.train, "train_pass", real)
    train(tiny_train_config(data, epochs=3), tmp_path / "r", progress=False)
    assert [json.loads(x)["epoch"] for x in (tmp_path / "r" / "log.jsonl").read_text().splitlines()] == [1, 2, 3]


def test_finished_run_with_other_epochs(run_copy, data, caplog):
    before = snapshot(run_copy)
    with caplog.at_level(logging.INFO):
        train(tiny_train_config(data, epochs=1), run_copy, progress=False)
    assert "already trained for 2 epochs" in caplog.text
    assert snapshot(run_copy) == before  # the 2-epoch model is not re-stamped "epochs: 1"
    _, ck = PoseModel.load(run_copy / "model.pt")
    assert ck["train_config"]["epochs"] == 2
    # more epochs: it continues to the new count, and every record says so
    train(tiny_train_config(data, epochs=3), run_copy, progress=False)
    _, ck = PoseModel.load(run_copy / "model.pt")
    assert ck["train_config"]["epochs"] == 3 and load_checkpoint(run_copy / "checkpoint.pt")["done"] == 3
    assert json.loads((run_copy / "config.json").read_text())["train"]["epochs"] == 3
    assert [json.loads(x)["epoch"] for x in (run_copy / "log.jsonl").read_text().splitlines()] == [1, 2, 3]


def test_checkpoint_past_the_count_without_model_is_refused(run_copy, data):
    (run_copy / "model.pt").unlink()
    with pytest.raises(ValueError, match="holds a run of 2 epochs, more than the 1"):
        train(tiny_train_config(data, epochs=1), run_copy, progress=False)
    assert not (run_copy / "model.pt").exists()


def test_finished_nvsm_run_is_left_alone(data, tmp_path, caplog):
    from nvsm.nvsm import NVSMConfig, train_nvsm

    tc = tiny_train_config(data, method="nvsm", shots=3)
    out = train_nvsm(
        tc, NVSMConfig(rounds=2, steps_per_round=1, elevation_offsets_deg=(0.0,)), tmp_path / "nv", progress=False
    )
    before = snapshot(out)
    with caplog.at_level(logging.INFO):
        train_nvsm(tc, NVSMConfig(rounds=1, steps_per_round=1, elevation_offsets_deg=(0.0,)), out, progress=False)
    assert "already trained for 2 rounds" in caplog.text and snapshot(out) == before
    assert PoseModel.load(out / "model.pt")[1]["nvsm_config"]["rounds"] == 2


# ---------------------------------------------------------------------------- 8. nvsm info says why GL failed


def test_info_reports_the_gl_error(monkeypatch, capsys):
    import nvsm.render as R
    import nvsm.render.raster_gl as rgl

    class Broken:
        def __init__(self):
            raise rgl.GLUnavailable("no EGL display (simulated)")

    monkeypatch.setattr(rgl, "GLRasterizer", Broken)
    monkeypatch.setattr(R, "_GL_INSTANCE", None)
    monkeypatch.setattr(R, "_GL_FAILED", None)
    assert main(["info"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["gl_backend"] is False and "simulated" in info["gl_error"]
    assert R.gl_error() == info["gl_error"]
