"""The README's Python example (and its copy in docs/python-api.md) runs as written; so does
docs/adding-a-method.md's worked skeleton, in the bench.

The example names a run (``runs/nvsm_car7``, the run the README's quick start trains), a photo
(``photo.jpg``) and a dataset (``data/synth``); this test makes small ones (a random-weight model,
a rendered photo, three rendered crops) and runs the block with those three strings replaced.
"""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from common import CROP, FOCAL, make_run, render_photo, write_tiny_dataset
from nvsm.api import load_run
from nvsm.data.format import Annotation, DatasetWriter
from nvsm.mesh import CATEGORY_DIMENSIONS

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


@pytest.mark.slow  # 12 s on 2 shared cores (a fresh interpreter, the ImageNet trunk)
def test_adding_a_method_skeleton_runs_in_the_bench(tmp_path):
    """docs/adding-a-method.md's worked skeleton, registered as its page says (here by executing the
    block in a fresh interpreter, so the registry of this process is left alone), trains and is
    evaluated by `nvsm bench`'s runner, which writes its row."""
    code = python_block(ROOT / "docs/adding-a-method.md", "## Worked skeleton")
    (tmp_path / "nearest_doc.py").write_text(code)
    run = load_run(make_run(tmp_path / "model"))
    data = tmp_path / "data"
    with DatasetWriter(data, source="synthetic", generator={"cuboid_ranges": {"car": CATEGORY_DIMENSIONS["car"]}}) as w:
        for k, (az, split) in enumerate([(30.0, "train"), (150.0, "train"), (260.0, "train"), (90.0, "test")]):
            rec = Annotation(
                id=f"r{k}",
                image="",
                category="car",
                azimuth=math.radians(az),
                elevation=0.2,
                theta=0.0,
                distance=5.0,
                focal=FOCAL,
                principal=[CROP[1] / 2, CROP[0] / 2],
                bbox=[0.0, 0.0, float(CROP[1]), float(CROP[0])],
                height=CROP[0],
                width=CROP[1],
                instance=f"{split}{k}",
                source="synthetic",
                occlusion_level=0,
            )
            w.add(rec, Image.fromarray(render_photo(run, CROP, FOCAL, az)), split=split)
    script = (
        "import json, sys\n"
        "import nearest_doc  # registers 'nearest'\n"
        "from nvsm.bench import BenchConfig, run_bench\n"
        f"cfg = BenchConfig(name='doc', data={str(data)!r}, out={str(tmp_path / 'bench')!r}, methods=('nearest',),\n"
        "                  categories=('car',), shots=(2,), seeds=(0,))\n"
        "print(json.dumps(json.loads(run_bench(cfg, progress=False).read_text())['runs']))\n"
    )
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT / "src"), str(tmp_path)]), "OMP_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    runs = json.loads(done.stdout.strip().splitlines()[-1])
    assert list(runs) == ["nearest/car/shots2_seed0"] and runs["nearest/car/shots2_seed0"]["status"] == "ok", runs
    assert "| Nearest |" in (tmp_path / "bench" / "tables.md").read_text()
