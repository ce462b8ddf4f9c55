"""The README's Python example (and its copy in docs/python-api.md) runs as written.

The example names a run (``runs/nvsm_car7``, the run the README's quick start trains), a photo
(``photo.jpg``) and a dataset (``data/synth``); this test makes small ones (a random-weight model,
a rendered photo, three rendered crops) and runs the block with those three strings replaced.
"""

from __future__ import annotations

import re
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
