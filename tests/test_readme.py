"""The README's Python example (and its copy in docs/python-api.md) runs as written; so does
docs/adding-a-method.md's worked skeleton, in the bench.

The example names a run (``runs/nvsm_car7``, the run the README's quick start trains), a photo
(``photo.jpg``) and a dataset (``data/synth``); this test makes small ones (a random-weight model,
a rendered photo, three rendered crops) and runs the block with those three strings replaced.
"""

from __future__ import annotations

import json
import re
import sys
import types
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from common import make_run, write_tiny_dataset
from nvsm.api import load_run

ROOT = Path(__file__).resolve().parents[1]
PLACEHOLDERS = ("runs/nvsm_car7", "photo.jpg", "data/synth")


def python_block(path: Path, heading: str | None) -> str:
    """The first ```python block of ``path`` (after the line ``heading`` when given)."""
    text = path.read_text()
    if heading is not None:
        assert heading in text.splitlines(), f"{path.name}: no {heading!r} section"
        text = text[text.index(heading + "\n") :]
    m = re.search(r"^```python\n(.*?)^```", text, re.S | re.M)
    assert m, f"{path.name}: no ```python block" + (f" under {heading!r}" if heading else "")
    return m.group(1)


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, str]:
    tmp = tmp_path_factory.mktemp("readme")
    run = make_run(tmp / "run")
    data = write_tiny_dataset(load_run(run), tmp / "data")
    photo = np.full((360, 640, 3), 60, np.uint8)
    photo[60:330, 40:600] = np.random.default_rng(0).integers(0, 255, (270, 560, 3), dtype=np.uint8)
    Image.fromarray(photo).save(tmp / "photo.jpg")
    return dict(zip(PLACEHOLDERS, (str(run), str(tmp / "photo.jpg"), str(data))))


@pytest.mark.parametrize("page, heading", [("README.md", "## Python"), ("docs/python-api.md", None)])
def test_python_example_runs(page, heading, files, capsys):
    code = python_block(ROOT / page, heading)
    for name, path in files.items():
        assert f'"{name}"' in code, f"{page}: the example no longer uses {name!r}; update this test"
        code = code.replace(f'"{name}"', repr(path))
    ns: dict = {"__name__": "__readme__"}
    exec(compile(code, f"{page} (python example)", "exec"), ns)
    assert ns["pose"].box == (40.0, 60.0, 600.0, 330.0) and ns["pose"].image_size == (360, 640)
    assert [p.box for p in ns["poses"]] == [(40.0, 60.0, 600.0, 330.0), (0.0, 0.0, 640.0, 360.0)]
    assert ns["metrics"]["n_images"] == 3 and ns["metrics"]["data"] == files["data/synth"]
    printed = capsys.readouterr().out.splitlines()
    assert printed[0] == f"{ns['pose'].azimuth} {ns['pose'].elevation} {ns['pose'].theta}"
    assert printed[-1] == str(ns["metrics"]["overall"]["acc_pi_6"])


def test_readme_and_docs_show_the_same_example():
    assert python_block(ROOT / "README.md", "## Python") == python_block(ROOT / "docs/python-api.md", None)


def test_adding_a_method_skeleton_runs_in_the_bench(tiny_data, tmp_path, monkeypatch):
    """docs/adding-a-method.md's worked skeleton, registered as its page says (here as the module
    ``selftrain_doc`` in a copy of the registry), trains through the engine and is evaluated by `nvsm
    bench`'s runner, which writes its row; the run folder holds what the engine writes at the start
    (config.json, config.yaml) and its checkpoint; a run killed in stage 2 resumes to the
    uninterrupted run's model; `nvsm.fit` of the run's config.yaml leaves the finished run alone."""
    import torch

    import nvsm
    import nvsm.methods.base as mb
    from nvsm.bench import BenchConfig, run_bench
    from nvsm.bench.plan import job_run, plan_jobs
    from nvsm.engine import Engine
    from nvsm.methods import trainable_methods

    monkeypatch.setattr(mb, "_REGISTRY", dict(mb._REGISTRY))
    module = types.ModuleType("selftrain_doc")
    monkeypatch.setitem(sys.modules, module.__name__, module)
    code = python_block(ROOT / "docs/adding-a-method.md", "## Worked skeleton")
    exec(compile(code, "docs/adding-a-method.md (worked skeleton)", "exec"), module.__dict__)
    assert "selftrain" in trainable_methods()

    out = tmp_path / "bench"
    cfg = BenchConfig(
        name="doc", data=str(tiny_data), out=str(out), methods=("selftrain",), categories=("car",), shots=(3,)
    )
    runs = json.loads(run_bench(cfg, progress=False).read_text())["runs"]
    assert list(runs) == ["selftrain/car/shots3_seed0"] and runs["selftrain/car/shots3_seed0"]["status"] == "ok", runs
    records = runs["selftrain/car/shots3_seed0"]["records"]
    assert sorted(r["occlusion_level"] for r in records) == [0, 1, 2, 3]
    assert all(r["pseudo"]["pool"] == 9 for r in records)  # 12 training images, 3 labelled
    assert "| Self-training |" in (out / "tables.md").read_text()
    run = out / "runs/selftrain/car/shots3_seed0"
    assert {"config.json", "config.yaml", "checkpoint.pt", "log.jsonl", "head.pt"} <= {p.name for p in run.iterdir()}

    # killed after a checkpoint in stage 2 (step 250 of 2 x 200), then resumed: it ends as the uninterrupted run
    end_unit = Engine.end_unit

    def killed(eng, done, row, target, state=None):
        stop = end_unit(eng, done, row, target, state)
        if done == 250:
            eng.save(done, **state)
            raise KeyboardInterrupt
        return stop

    spec, again = job_run(cfg, plan_jobs(cfg)[0]), tmp_path / "killed"
    monkeypatch.setattr(Engine, "end_unit", killed)
    with pytest.raises(KeyboardInterrupt):
        spec.fit(again, progress=False)
    monkeypatch.setattr(Engine, "end_unit", end_unit)
    assert {p.name for p in again.iterdir()} >= {"config.json", "config.yaml", "checkpoint.pt"}  # at the start
    assert not (again / "head.pt").exists()
    spec.fit(again, progress=False)
    heads = [torch.load(p / "head.pt", weights_only=True) for p in (run, again)]
    assert all(torch.equal(heads[0][k], heads[1][k]) for k in heads[0])
    losses = [[json.loads(r)["loss"] for r in (p / "log.jsonl").read_text().splitlines()] for p in (run, again)]
    assert losses[0] == losses[1] and len(losses[0]) == 400

    # nvsm.fit (nvsm train --config) of the run's config.yaml: the finished run is left alone
    files = ("head.pt", "log.jsonl", "config.yaml")  # nothing rewritten: its model file is head.pt
    before = [(run / f).stat().st_mtime_ns for f in files], (run / "log.jsonl").read_text()
    assert nvsm.fit(run / "config.yaml", out=run, progress=False) == run  # not a pose model: the run folder
    assert before == ([(run / f).stat().st_mtime_ns for f in files], (run / "log.jsonl").read_text())
