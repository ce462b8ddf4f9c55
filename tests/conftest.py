"""Fixtures every test file may use: the tiny rendered datasets, built once a session, and
``two_threads`` (torch at 2 intra-op threads for one test). Their settings,
and the tiny training configuration (``common.tiny_train_config``), are written once, in ``common.py``.

- ``tiny_data``: cars, :data:`common.TINY_DATA` (12 training images, 3 test images at each of the 4
  occlusion levels, data seed 1).
- ``tiny_data_car_boat``: cars and boats, :data:`common.TINY_CAR_BOAT` (10 training images and 3 test
  images at each level of each category, data seed 3), for what needs two categories (the bench
  pools them; ``nvsm.data.synth`` builds several).

The datasets are shared by every test that asks for them, so no test may write into them: copy one
(``shutil.copytree``) to break or extend it. A test that writes into one fails the session (the
files are compared with what was built when the session ends).

The shared data folder (real frames and photographs) is ``$NVSM_SHARED``; when the variable is not
set and ``../shared`` exists beside the repository, it is set to that here, so the library and the
tests find it through the variable alone (:func:`common.shared_data`).
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import pytest

from common import TINY_CAR_BOAT, tiny_synth_config

REPO = Path(__file__).resolve().parents[1]

if (REPO.parent / "shared").is_dir():
    os.environ.setdefault("NVSM_SHARED", str(REPO.parent / "shared"))


def _contents(folder: Path) -> dict[str, str]:
    """Every file below ``folder``: relative path -> SHA-256 of its bytes."""
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def _shared_dataset(tmp_path_factory, name: str, **overrides):
    """Build the tiny dataset with ``overrides`` once; after the session, check nothing changed in it."""
    from nvsm.data.synth import build_synth

    out = build_synth(tmp_path_factory.mktemp(name) / "ds", tiny_synth_config(**overrides), progress=False)
    built = _contents(out)
    yield out
    now = _contents(out)
    changed = sorted(k for k in built.keys() | now.keys() if built.get(k) != now.get(k))
    assert not changed, f"a test wrote into the shared dataset {name} (copy it instead): {changed[:10]}"


@pytest.fixture
def two_threads():
    """torch at 2 intra-op threads for the test (torch's default on the 2-core machine), restored after."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(2)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="session")
def tiny_data(tmp_path_factory) -> Path:
    """The tiny car dataset (:data:`common.TINY_DATA`): read it, never write into it."""
    yield from _shared_dataset(tmp_path_factory, "tiny")


@pytest.fixture(scope="session")
def tiny_data_car_boat(tmp_path_factory) -> Path:
    """Cars and boats (:data:`common.TINY_CAR_BOAT`): read it, never write into it."""
    yield from _shared_dataset(tmp_path_factory, "tiny-car-boat", **TINY_CAR_BOAT)
