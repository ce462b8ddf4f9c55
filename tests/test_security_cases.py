"""What nvsm guarantees with hostile or damaged inputs, kills and full disks: one table of cases.

Each row of :data:`CASES` damages a copy of a tiny dataset or run folder (or a tiny PASCAL3D+
release / photo folder), runs one command and asserts its exit status, that its one-line message
names the file, field or flag, and that nothing was written or lost (the folders it must leave alone
are compared file by file). docs/security.md lists the same cases. The cases that need a process of
their own (kill -9) or a simulated full disk follow the table. Tiny procedural data: seconds each.
"""

from __future__ import annotations

import builtins
import errno
import hashlib
import importlib.util
import io
import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

import nvsm.io
from common import train_flags
from nvsm.cli import main
from nvsm.io import load_checkpoint

SRC = str(Path(__file__).parents[1] / "src")
TINY_FLAGS = ["--category", "car", *train_flags(), "--no-progress"]


def snapshot(folder: Path) -> dict[str, str]:
    """Every entry below ``folder`` (relative path -> SHA-256, or its kind): "nothing written or lost"."""
    out = {}
    for p in sorted(folder.rglob("*")):
        rel = str(p.relative_to(folder))
        if p.is_symlink() or not p.exists():
            out[rel] = "link"
        elif p.is_file():
            out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
        elif not p.is_dir():
            out[rel] = "special"
    return out


def one_line_error(caplog) -> str:
    errs = [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errs) == 1, [r.getMessage() for r in errs]
    msg = errs[0].getMessage()
    assert "\n" not in msg and errs[0].exc_info is None, msg
    return msg


@pytest.fixture(scope="module")
def data(tiny_data) -> Path:
    return tiny_data


@pytest.fixture(scope="module")
def run(data, tmp_path_factory) -> Path:
    """A finished tiny NeMo run of 2 epochs, trained by the command (so the command resumes it)."""
    out = tmp_path_factory.mktemp("sec") / "run"
    assert main(["train", "--data", str(data), "--out", str(out), "--epochs", "2", *TINY_FLAGS]) == 0
    return out


def train_args(data: Path, out: Path, *extra: str) -> list[str]:
    return ["train", "--data", str(data), "--out", str(out), *TINY_FLAGS, *extra]


def eval_args(run: Path, data: Path, *extra: str) -> list[str]:
    return ["eval", "--run", str(run), "--data", str(data), "--steps", "1", "--limit", "2", "--no-progress", *extra]


def _pascal3d():
    spec = importlib.util.spec_from_file_location("p3d_release", Path(__file__).parent / "data" / "test_pascal3d.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


# ---------------------------------------------------------------------------------- the table


@dataclass
class Ctx:
    """What a case works on: copies of the dataset and run, a scratch folder, an outside folder."""

    data: Path
    run: Path
    tmp: Path
    outside: Path
    origin: Path  # the undamaged dataset the run was trained on
    extra: dict = field(default_factory=dict)  # paths a case names in its needles

    def record(self, split: str = "test", line: int = 1) -> tuple[Path, dict]:
        ann = self.data / "car" / split / "annotations.jsonl"
        return ann, json.loads(ann.read_text().splitlines()[line - 1])

    def set_record(self, split: str, line: int, **kw) -> Path:
        ann = self.data / "car" / split / "annotations.jsonl"
        lines = ann.read_text().splitlines()
        lines[line - 1] = json.dumps({**json.loads(lines[line - 1]), **kw})
        ann.write_text("\n".join(lines) + "\n")
        return ann

    def edit_meta(self, fn) -> Path:
        p = self.data / "dataset.json"
        meta = json.loads(p.read_text())
        fn(meta)
        p.write_text(json.dumps(meta))
        return p

    def edit_model(self, fn) -> Path:
        p = self.run / "model.pt"
        ck = load_checkpoint(p)
        fn(ck)
        torch.save(ck, p)
        return p

    def edit_checkpoint(self, fn) -> Path:
        p = self.run / "checkpoint.pt"
        ck = load_checkpoint(p)
        fn(ck)
        torch.save(ck, p)
        return p


@dataclass
class Case:
    """One row: ``setup`` damages the copies and returns the command line; the command must exit
    ``code`` with one error line holding ``needles`` (formatted with the context's paths), leaving
    the folders ``keep`` (of ``data``, ``run``, ``outside``) as ``setup`` left them."""

    name: str
    setup: Callable[[Ctx], list[str]]
    needles: tuple[str, ...]
    code: int = 2
    keep: tuple[str, ...] = ("data", "run", "outside")
    argparse: bool = False  # refused by the option parser (SystemExit, message on stderr)
    check: Callable[[Ctx, str], None] | None = None  # more checks (with the command's stdout)


def _fifo_image(c: Ctx) -> list[str]:
    ann, rec = c.record("test", 1)
    img = ann.parent / rec["image"]
    img.unlink()
    os.mkfifo(img)
    return eval_args(c.run, c.data, "--out", str(c.tmp / "ev"))


def _fifo_checked(c: Ctx, out: str) -> None:
    res = json.loads(next((c.tmp / "ev").glob("*.json")).read_text())
    _, rec = c.record("test", 1)
    assert "FIFO" in res["unreadable"][rec["id"]] and rec["id"] in res["failed"]


def _link_out_of_dataset(c: Ctx) -> list[str]:
    # a record's image that is a link inside the split folder to a file outside the dataset
    ann, rec = c.record("test", 1)
    img = ann.parent / rec["image"]
    shutil.copy(img, c.outside / "x.png")
    img.unlink()
    img.symlink_to(c.outside / "x.png")
    return eval_args(c.run, c.data)


def _pascal3d_link(kind: str) -> Callable[[Ctx], list[str]]:
    def setup(c: Ctx) -> list[str]:
        p3d = _pascal3d()
        release = p3d.build_release(c.tmp / "PASCAL3D+_release1.1")
        name = "n0001_b"
        target = (
            release / "Annotations/car_imagenet" / f"{name}.mat"
            if kind == "mat"
            else release / "Images/car_imagenet" / f"{name}.JPEG"
        )
        shutil.move(target, c.outside / target.name)
        target.symlink_to(c.outside / target.name)
        c.extra["file"] = str(target)
        return ["data", "pascal3d", "--root", str(release), "--out", str(c.tmp / "p3d"), "--scale", "0.25"]

    return setup


def _photos_link(c: Ctx) -> list[str]:
    root = c.tmp / "photos"
    (root / "images").mkdir(parents=True)
    Image.new("RGB", (80, 60), (90, 90, 90)).save(root / "images" / "p0.jpg")
    Image.new("RGB", (80, 60), (200, 40, 40)).save(c.outside / "secret.jpg")
    (root / "images" / "p1.jpg").symlink_to(c.outside / "secret.jpg")
    index = c.tmp / "index.jsonl"
    index.write_text("".join(json.dumps({"file": f"images/p{i}.jpg", "dataset": "d"}) + "\n" for i in range(2)))
    c.extra["file"] = str(root / "images" / "p1.jpg")
    return ["data", "photos", "--index", str(index), "--root", str(root), "--out", str(c.tmp / "ph"), "--no-progress"]


def _not_utf8(c: Ctx) -> list[str]:
    ann = c.data / "car/test/annotations.jsonl"
    ann.write_bytes(ann.read_bytes().replace(b'"car"', b'"c\xe9r"', 1))
    return eval_args(c.run, c.data)


def _record(split: str, **kw) -> Callable[[Ctx], list[str]]:
    def setup(c: Ctx) -> list[str]:
        c.set_record(split, 1, **kw)
        return eval_args(c.run, c.data) if split == "test" else train_args(c.data, c.tmp / "new", "--epochs", "1")

    return setup


def _empty_train(c: Ctx) -> list[str]:
    (c.data / "car/train/annotations.jsonl").write_text("")
    return train_args(c.data, c.tmp / "new", "--epochs", "1")


def _cuboid(value) -> Callable[[Ctx], list[str]]:
    def setup(c: Ctx) -> list[str]:
        c.edit_meta(lambda m: m["generator"]["cuboid_ranges"].__setitem__("car", value))
        return train_args(c.data, c.tmp / "new", "--epochs", "1")

    return setup


def _model(fn, cmd: str = "eval") -> Callable[[Ctx], list[str]]:
    def setup(c: Ctx) -> list[str]:
        c.edit_model(fn)
        return eval_args(c.run, c.data, "--out", str(c.tmp / "ev"))

    return setup


def _resume(fn=None, config=None) -> Callable[[Ctx], list[str]]:
    def setup(c: Ctx) -> list[str]:
        if fn is not None:
            c.edit_checkpoint(fn)
        if config is not None:
            p = c.run / "config.json"
            p.write_text(json.dumps(config(json.loads(p.read_text()))))
        return train_args(c.origin, c.run, "--epochs", "3")

    return setup


def _unknown_model_field(ck):
    ck["model_config"]["antialias"] = True  # a newer nvsm's optional setting
    ck["nvsm_version"] = "9.9.0"


def _newer_required(ck):
    ck["model_config"]["mesh_kind"] = "lattice"
    del ck["model_config"]["focal"]
    ck["nvsm_version"] = "9.9.0"


def _evaluated(c: Ctx, out: str) -> None:
    assert list((c.tmp / "ev").glob("eval_*.json")), "the evaluation was not written"


def _synth(*flags: str) -> Callable[[Ctx], list[str]]:
    def setup(c: Ctx) -> list[str]:
        return ["data", "synth", "--out", str(c.tmp / "s"), "--procedural", "--categories", "car", *flags]

    return setup


def _payload(c: Ctx) -> list[str]:
    class Payload:
        def __reduce__(self):
            return (builtins.open, (str(c.outside / "marker"), "w"))

    torch.save({"payload": Payload()}, c.run / "model.pt")
    return eval_args(c.run, c.data)


CASES = [
    # -------- nothing outside its root, nothing that hangs
    Case("eval-fifo-image", _fifo_image, (), code=0, keep=("data", "run"), check=_fifo_checked),
    Case("eval-image-link-out", _link_out_of_dataset, ("{data}/car/test/annotations.jsonl:1", "outside")),
    Case("pascal3d-mat-link-out", _pascal3d_link("mat"), ("{file}", "outside")),
    Case("pascal3d-jpeg-link-out", _pascal3d_link("jpeg"), ("{file}", "outside")),
    Case("photos-link-out", _photos_link, ("{file}", "outside")),
    # -------- numbers that cannot train
    Case("synth-train-negative", _synth("--train", "-1"), ("--train", "must be >= 0"), argparse=True),
    Case("synth-scale-zero", _synth("--scale", "0"), ("--scale", "must be > 0"), argparse=True),
    Case("synth-scale-nan", _synth("--scale", "nan"), ("--scale", "finite"), argparse=True),
    Case("train-lr-inf", lambda c: train_args(c.data, c.tmp / "new", "--lr", "inf"), ("--lr", "finite"), argparse=True),
    Case(
        "train-weight-decay-inf",
        lambda c: train_args(c.data, c.tmp / "new", "--weight-decay", "inf"),
        ("--weight-decay", "finite"),
        argparse=True,
    ),
    # -------- damaged records and dataset.json
    Case("record-principal-number", _record("test", principal=5), ("annotations.jsonl:1", "principal")),
    Case("record-height-string", _record("test", height="128"), ("annotations.jsonl:1", "height")),
    Case("record-principal-nan", _record("test", principal=[float("nan"), 3.0]), ("annotations.jsonl:1", "principal")),
    Case("record-bbox-short", _record("train", bbox=[0, 0, 1]), ("car/train/annotations.jsonl:1", "bbox")),
    Case("annotations-not-utf8", _not_utf8, ("{data}/car/test/annotations.jsonl", "UTF-8")),
    Case("empty-train-split", _empty_train, ("{data}/car/train/annotations.jsonl", "no records")),
    Case("cuboid-one-axis", _cuboid([[0, 1]]), ("{data}/dataset.json", "cuboid_ranges")),
    Case("cuboid-nan", _cuboid([[float("nan"), 1], [0, 1], [0, 1]]), ("{data}/dataset.json", "cuboid_ranges")),
    # -------- run files from another version, or damaged
    Case("model-newer-optional-field", _model(_unknown_model_field), (), code=0, check=_evaluated),
    Case("model-older-lacks-default", _model(lambda ck: ck["model_config"].pop("momentum")), (), code=0),
    Case(
        "model-newer-required-field",
        _model(_newer_required),
        ("{run}/model.pt", "made by nvsm 9.9.0, this is"),
    ),
    Case(
        "model-extra-tensor",
        _model(lambda ck: ck["state"].__setitem__("extra.weight", torch.zeros(3))),
        ("{run}/model.pt", "extra.weight"),
    ),
    Case(
        "model-config-wrong-type", _model(lambda ck: ck["model_config"].__setitem__("dim", "16")), ("model.pt", "dim")
    ),
    Case("config-json-list", _resume(config=lambda cfg: [cfg]), ("{run}/config.json", "JSON object")),
    Case(
        "config-json-train-string",
        _resume(config=lambda cfg: {**cfg, "train": "fast"}),
        ("{run}/config.json", "'train'"),
    ),
    Case(
        "config-json-newer-setting",
        _resume(config=lambda cfg: {**cfg, "nvsm_version": "9.9.0", "train": {**cfg["train"], "ema": 0.5}}),
        ("{run}/config.json", "ema", "made by nvsm 9.9.0, this is"),
    ),
    Case("checkpoint-done-negative", _resume(lambda ck: ck.__setitem__("done", -3)), ("{run}/checkpoint.pt", "done")),
    Case(
        "checkpoint-generator-state",
        _resume(lambda ck: ck.__setitem__("background_rng", [1, 2, 3])),
        ("{run}/checkpoint.pt", "background_rng"),
    ),
    # -------- a refused re-run writes nothing
    Case("train-finished-other-epochs", lambda c: train_args(c.origin, c.run, "--epochs", "1"), (), code=0),
    # -------- the first pass's cases, kept
    Case("model-payload", _payload, ("{run}/model.pt", "refused")),
    Case("record-dotdot-image", _record("test", image="../../../x.png"), ("annotations.jsonl:1", "outside")),
    Case(
        "train-epochs-zero", lambda c: train_args(c.data, c.tmp / "new", "--epochs", "0"), ("--epochs",), argparse=True
    ),
]


class _Hang(Exception):
    pass


def _alarm(signum, frame):
    raise _Hang("the command blocked")


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_case(case: Case, data, run, tmp_path, caplog, capsys):
    c = Ctx(
        Path(shutil.copytree(data, tmp_path / "ds")),
        Path(shutil.copytree(run, tmp_path / "run")),
        tmp_path / "work",
        tmp_path / "outside",
        data,
    )
    c.outside.mkdir()
    c.tmp.mkdir()
    argv = case.setup(c)
    before = {k: snapshot(getattr(c, k)) for k in case.keep}
    caplog.set_level(logging.WARNING)
    old = signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(60)  # a command that blocks (a FIFO) fails the case instead of hanging the suite
    try:
        if case.argparse:
            with pytest.raises(SystemExit) as exc:
                main(argv)
            code, msg = exc.value.code, capsys.readouterr().err
        else:
            code = main(argv)
            msg = one_line_error(caplog) if case.code else ""
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)
    out = capsys.readouterr().out
    assert code == case.code, (code, msg, caplog.text[-2000:])
    paths = {"data": c.data, "run": c.run, **c.extra}
    for n in case.needles:
        assert n.format(**paths) in msg, (n.format(**paths), msg)
    if case.code == 0 and not case.argparse:
        assert not [r for r in caplog.records if r.levelno >= logging.ERROR and "counted as a failed" not in r.message]
    for k in case.keep:
        assert snapshot(getattr(c, k)) == before[k], f"{k} changed"
    if case.code:  # a refused command wrote nothing: no output folder, no temporary file
        assert not [p.name for p in c.tmp.iterdir() if p.name not in ("PASCAL3D+_release1.1", "photos", "index.jsonl")]
    if case.check is not None:
        case.check(c, out)


def test_newer_optional_model_field_warns(run, data, tmp_path, caplog):
    r = Path(shutil.copytree(run, tmp_path / "run"))
    Ctx(data, r, tmp_path, tmp_path, data).edit_model(_unknown_model_field)
    with caplog.at_level(logging.WARNING):
        assert main(eval_args(r, data, "--out", str(tmp_path / "ev"))) == 0
    assert "antialias" in caplog.text and "made by nvsm 9.9.0" in caplog.text


# ------------------------------------------------------------------------- a diverged training run


def test_non_finite_loss_stops_and_keeps_the_last_good_checkpoint(run, data, tmp_path, monkeypatch, caplog):
    import nvsm.train

    r = Path(shutil.copytree(run, tmp_path / "run"))
    good = {n: (r / n).read_bytes() for n in ("checkpoint.pt", "model.pt")}
    real = nvsm.train.train_step

    def diverged(*a, **kw):
        st = real(*a, **kw)
        return {**st, "loss": float("nan")}

    monkeypatch.setattr(nvsm.train, "train_step", diverged)
    assert main(train_args(data, r, "--epochs", "3")) == 2
    msg = one_line_error(caplog)
    assert "epoch 3/3" in msg and "nan" in msg and "--lr" in msg
    assert {n: (r / n).read_bytes() for n in good} == good  # the 2-epoch checkpoint and model kept
    assert not [p.name for p in r.iterdir() if "tmp" in p.name]


def test_overflowing_weights_are_never_saved(data, tmp_path, caplog):
    # a learning rate that is finite but makes the weights overflow on the first steps
    out = tmp_path / "r"
    assert main(train_args(data, out, "--epochs", "2", "--lr", "1e30")) == 2
    msg = one_line_error(caplog)
    assert "non-finite" in msg or "nan" in msg or "inf" in msg, msg
    assert not (out / "model.pt").exists() and not (out / "checkpoint.pt").exists()


# ------------------------------------------------------------------------------------ kill -9


def _kill_during(script: str, ready: Callable[[], bool], timeout: float = 120) -> None:
    """Run ``script`` in a fresh interpreter, wait until ``ready()``, then kill -9 it."""
    env = {**os.environ, "PYTHONPATH": SRC, "OMP_NUM_THREADS": "1"}
    p = subprocess.Popen([sys.executable, "-c", textwrap.dedent(script)], env=env)
    try:
        t0 = time.monotonic()
        while not ready():
            assert p.poll() is None, "the process ended before the moment to kill it"
            assert time.monotonic() - t0 < timeout, "never reached the moment to kill it"
            time.sleep(0.05)
        p.send_signal(signal.SIGKILL)
    finally:
        p.wait()


PAUSE_IN_SAVE = """
import time, torch, sys
real = torch.save
def paused(obj, f, *a, **kw):
    if ".{name}.tmp-" in str(getattr(f, "name", f)):
        f.write(b"PK partial")
        f.flush()
        time.sleep(600)  # killed here, inside the write
    return real(obj, f, *a, **kw)
torch.save = paused
from nvsm.cli import main
main({argv!r})
"""


@pytest.mark.slow
@pytest.mark.parametrize("name", ["checkpoint.pt", "model.pt"])
def test_kill_during_a_checkpoint_write_leaves_nothing_after_the_next_run(name, run, data, tmp_path):
    r = Path(shutil.copytree(run, tmp_path / "run"))
    good = (r / name).read_bytes()
    argv = train_args(data, r, "--epochs", "3")
    _kill_during(PAUSE_IN_SAVE.format(name=name, argv=argv), lambda: bool(list(r.glob(f".{name}.tmp-*"))))
    assert (r / name).read_bytes() == good and list(r.glob(f".{name}.tmp-*"))  # old file kept; debris left
    (r / "nvsm.lock").unlink(missing_ok=True)  # (a killed process's lock is taken over anyway)
    assert main(argv) == 0
    assert load_checkpoint(r / "checkpoint.pt")["done"] == 3
    assert not [p.name for p in r.iterdir() if ".tmp-" in p.name]


PAUSE_IN_SYNTH = """
import time
import numpy as np
from nvsm.data import format as F, synth as S
real = F.DatasetWriter.add
def paused(self, *a, **kw):
    out = real(self, *a, **kw)
    if sum(len(v) for v in self._records.values()) >= 2:
        time.sleep(600)  # killed here, half-way through the dataset
    return out
F.DatasetWriter.add = paused
# one grey background, not the ~70 installed photos (decoding them takes seconds): this run is killed
S.load_backgrounds = lambda *a, **kw: [S.Background("grey", np.full((256, 256, 3), 128, np.uint8))]
from nvsm.cli import main
main({argv!r})
"""


@pytest.mark.slow
@pytest.mark.parametrize("overwrite", [False, True])
def test_kill_during_synth_leaves_nothing_after_the_next_run(overwrite, data, tmp_path):
    out = tmp_path / "s"
    if overwrite:
        shutil.copytree(data, out)
    before = snapshot(out) if overwrite else None
    argv = ["data", "synth", "--out", str(out), "--procedural", "--categories", "car", "--train", "3", "--test", "1"]
    argv += ["--scale", "0.25", "--no-progress"] + (["--overwrite"] if overwrite else [])
    _kill_during(
        PAUSE_IN_SYNTH.format(argv=argv), lambda: len(list(tmp_path.glob(".s.tmp-*/car/*/images/*"))) >= 2, 300
    )
    assert list(tmp_path.glob(".s.tmp-*"))  # the killed run's debris
    assert (snapshot(out) == before) if overwrite else not out.exists()  # the old result or none
    assert main(argv[:-1] + ["--overwrite"] if overwrite else argv) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s"]  # no temporary folder beside it


def test_clean_temporaries_keeps_a_running_writers(tmp_path):
    from nvsm.io import clean_temporaries

    (tmp_path / f".x.tmp-{os.getpid()}").write_text("mine")
    (tmp_path / ".x.tmp-999999999").write_text("dead")
    (tmp_path / ".y.tmp-999999999").mkdir()
    (tmp_path / "x.tmp-1").write_text("not ours")
    assert sorted(p.name for p in clean_temporaries(tmp_path, ("x",))) == [".x.tmp-999999999"]
    assert sorted(p.name for p in tmp_path.iterdir()) == [f".x.tmp-{os.getpid()}", ".y.tmp-999999999", "x.tmp-1"]


# ---------------------------------------------------------------------------------- full disks


def test_eval_on_a_full_disk_is_refused_before_the_work(run, data, tmp_path, monkeypatch, caplog):
    import nvsm.api

    def never(*a, **kw):
        raise AssertionError("evaluated although the disk is full")

    monkeypatch.setattr(nvsm.api, "evaluate_model", never)  # what `nvsm eval` calls
    real = shutil.disk_usage
    monkeypatch.setattr(shutil, "disk_usage", lambda p: real(p)._replace(free=1000))
    out = tmp_path / "ev"
    assert main(eval_args(run, data, "--out", str(out))) == 2
    msg = one_line_error(caplog)
    assert str(out) in msg and "disk is full" in msg
    assert not out.exists() or not list(out.iterdir())


def _enospc_for(monkeypatch, match: str) -> None:
    """Writes of files whose name holds ``match`` fail as on a full disk (every way Python opens)."""
    real_open, real_io_open = builtins.open, io.open

    def opener(real):
        def fake(file, mode="r", *a, **kw):
            if isinstance(file, (str, os.PathLike)) and match in os.path.basename(os.fspath(file)):
                if any(m in mode for m in "wax"):
                    raise OSError(errno.ENOSPC, "No space left on device", os.fspath(file))
            return real(file, mode, *a, **kw)

        return fake

    monkeypatch.setattr(builtins, "open", opener(real_open))
    monkeypatch.setattr(io, "open", opener(real_io_open))


def test_eval_whose_write_fails_keeps_the_metrics(run, data, tmp_path, monkeypatch, caplog, capsys):
    out = tmp_path / "ev"
    _enospc_for(monkeypatch, "eval_")
    assert main(eval_args(run, data, "--out", str(out))) == 2
    msg = one_line_error(caplog)
    assert str(out) in msg and "eval_" in msg and ".json" in msg
    printed = capsys.readouterr().out
    res = json.loads(printed[printed.index("{") :])
    assert res["n_images"] == 2 and "overall" in res  # the computed result, on stdout
    assert not [p.name for p in out.iterdir()]  # nothing half-written, no temporary file


def test_predict_out_on_a_full_disk(run, data, tmp_path, monkeypatch, caplog, capsys):
    img = tmp_path / "car.png"
    Image.fromarray(np.full((60, 90, 3), 120, np.uint8)).save(img)
    out = tmp_path / "p.jsonl"
    _enospc_for(monkeypatch, "p.jsonl")
    assert main(["predict", "--run", str(run), str(img), "--out", str(out), "--no-progress"]) == 2
    msg = one_line_error(caplog)
    assert str(out) in msg and "free disk space" in msg
    assert '"image"' in capsys.readouterr().out  # the records are kept on stdout
    assert sorted(p.name for p in tmp_path.iterdir()) == ["car.png"]  # no p.jsonl, no p.jsonl.tmp


def test_images_are_bounded(tmp_path, monkeypatch):
    from nvsm.data.format import DatasetError, open_image

    Image.new("RGB", (300, 200)).save(tmp_path / "big.png")
    monkeypatch.setattr("nvsm.data.format.MAX_IMAGE_PIXELS", 300 * 200 - 1)
    with pytest.raises(DatasetError, match="300x200, more than"):
        open_image(tmp_path / "big.png")
    monkeypatch.setattr(nvsm.io, "MAX_FILE_BYTES", 10)
    with pytest.raises(nvsm.io.UnsafeFileError, match="more than the 10"):
        nvsm.io.open_regular(tmp_path / "big.png", "image", max_bytes=10)


def test_a_dataset_moved_aside_by_a_killed_writer_is_put_back(data, tmp_path):
    # killed between the writer's two renames: the old dataset is .NAME.old-PID, NAME is missing
    from nvsm.data.format import Dataset, DatasetWriter

    out = tmp_path / "ds"
    shutil.copytree(data, tmp_path / ".ds.old-999999999")
    with pytest.raises(FileExistsError, match="exists; pass --overwrite"):
        DatasetWriter(out, source="procedural")  # the old dataset is back, so it is not overwritten silently
    assert snapshot(out) == snapshot(data) and Dataset(out).categories == ["car"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]
