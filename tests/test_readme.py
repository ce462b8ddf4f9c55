"""The README's Python example (and its copy in docs/python-api.md) runs as written; so does
docs/adding-a-method.md's worked skeleton, in the bench.

The example names a run (``runs/nvsm_car7``, the run the README's quick start trains), a photo
(``photo.jpg``) and a dataset (``data/synth``); this test makes small ones (a random-weight model,
a rendered photo, three rendered crops) and runs the block with those three strings replaced.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from nvsm.api import load_run
from test_api import make_run, write_tiny_dataset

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


SKELETON_RUN = r"""
import json, os, sys
from pathlib import Path

import torch

import selftrain_doc  # registers 'selftrain', as the import line in nvsm/methods/__init__.py would
import nvsm
from nvsm.bench import BenchConfig, run_bench
from nvsm.bench.plan import job_run, plan_jobs
from nvsm.engine import Engine
from nvsm.methods import trainable_methods

data, out = sys.argv[1:3]
cfg = BenchConfig(name="doc", data=data, out=out, methods=("selftrain",), categories=("car",), shots=(3,), seeds=(0,))
facts = {"runs": json.loads(run_bench(cfg, progress=False).read_text())["runs"]}
run = Path(out, "runs/selftrain/car/shots3_seed0")
spec = job_run(cfg, plan_jobs(cfg)[0])
facts["files"] = sorted(os.listdir(run))
facts["trainable"] = "selftrain" in trainable_methods()

# killed after a checkpoint in stage 2, then resumed: it ends as the uninterrupted run did
end_unit = Engine.end_unit
def killed(eng, done, row, target, state=None):
    stop = end_unit(eng, done, row, target, state)
    if done == 250:
        eng.save(done, **state)
        raise KeyboardInterrupt
    return stop
Engine.end_unit = killed
again = Path(out, "killed")
try:
    spec.fit(again, progress=False)
except KeyboardInterrupt:
    facts["killed_files"] = sorted(os.listdir(again))
Engine.end_unit = end_unit
spec.fit(again, progress=False)
heads = [torch.load(Path(p, "head.pt"), weights_only=True) for p in (run, again)]
facts["same_head"] = all(torch.equal(heads[0][k], heads[1][k]) for k in heads[0])
losses = [[json.loads(r)["loss"] for r in Path(p, "log.jsonl").read_text().splitlines()] for p in (run, again)]
facts["same_losses"] = losses[0] == losses[1] and len(losses[0]) == 400

# nvsm.fit (nvsm train --config) of the run's config.yaml: the finished run is left alone
before = Path(run, "head.pt").stat().st_mtime_ns, Path(run, "log.jsonl").read_text()
facts["fit"] = str(nvsm.fit(run / "config.yaml", out=run, progress=False))
facts["left_alone"] = before == (Path(run, "head.pt").stat().st_mtime_ns, Path(run, "log.jsonl").read_text())
print(json.dumps(facts))
"""


def test_adding_a_method_skeleton_runs_in_the_bench(tiny_data, tmp_path):
    """docs/adding-a-method.md's worked skeleton, registered as its page says (here imported in a
    fresh interpreter, so the registry of this process is left alone), trains through the engine and
    is evaluated by `nvsm bench`'s runner, which writes its row: the run folder holds what the engine
    writes at the start (config.json, config.yaml) and its checkpoint; a run killed in stage 2
    resumes to the uninterrupted run's model; `nvsm.fit` of the run's config.yaml leaves it alone."""
    (tmp_path / "selftrain_doc.py").write_text(python_block(ROOT / "docs/adding-a-method.md", "## Worked skeleton"))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT / "src"), str(tmp_path)]), "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-c", SKELETON_RUN, str(tiny_data), str(tmp_path / "bench")]
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    facts = json.loads(done.stdout.strip().splitlines()[-1])
    runs = facts["runs"]
    assert list(runs) == ["selftrain/car/shots3_seed0"] and runs["selftrain/car/shots3_seed0"]["status"] == "ok", runs
    records = runs["selftrain/car/shots3_seed0"]["records"]
    assert sorted(r["occlusion_level"] for r in records) == [0, 1, 2, 3]
    assert all(r["pseudo"]["pool"] == 9 for r in records)  # 12 training images, 3 labelled
    assert "| Self-training |" in (tmp_path / "bench" / "tables.md").read_text()
    assert {"config.json", "config.yaml", "checkpoint.pt", "log.jsonl", "head.pt"} <= set(facts["files"])
    assert {"config.json", "config.yaml", "checkpoint.pt"} <= set(facts["killed_files"])
    assert "head.pt" not in facts["killed_files"]
    assert facts["same_head"] and facts["same_losses"]
    assert facts["trainable"] and facts["left_alone"]
    assert facts["fit"] == str(tmp_path / "bench/runs/selftrain/car/shots3_seed0")  # not a pose model: the folder
