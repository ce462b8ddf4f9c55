"""The typed configuration classes (nvsm.configs), all of them at once: every class checks its
settings when built (a number below its range is refused naming ``Class.field``), the defaults
survive a round trip through a plain dict (as a run file stores them), the modules stay torch-free
(only the standard library and :mod:`nvsm.settings`), and the shipped YAML files are mappings.
What each setting does is tested where it is used (``test_config.py``: run files and ``nvsm
train``'s options; ``test_pose.py``, ``test_nvsm.py``, ...)."""

from __future__ import annotations

import ast
import dataclasses
import sys
from pathlib import Path

import pytest

import nvsm.configs as C
from nvsm.settings import read_yaml

CONFIGS = Path(C.__file__).parent
REQUIRED = {"TrainConfig": {"data": "data/synth", "category": "car"}}
"""What a class needs that has no default."""


def build(name: str, **kw):
    return getattr(C, name)(**{**REQUIRED.get(name, {}), **kw})


@pytest.mark.parametrize("name", C.__all__)
def test_defaults_round_trip_through_a_plain_dict(name):
    made = build(name)
    again = getattr(C, name)(**dataclasses.asdict(made))
    assert again == made


@pytest.mark.parametrize("name", C.__all__)
def test_every_class_refuses_a_number_below_its_range_naming_the_field(name):
    ranged = [f for f in dataclasses.fields(getattr(C, name)) if f.metadata.get("low") is not None]
    assert ranged, f"{name} has no setting with a range"
    defaults = dataclasses.asdict(build(name))
    for f in ranged:
        low, default = f.metadata["low"], defaults[f.name]
        below = low - (0.5 if isinstance(default, float) or isinstance(low, float) else 1)
        value = (below,) if isinstance(default, tuple) else below
        with pytest.raises(ValueError, match=rf"^{name}\.{f.name}(\[0\])?: must be >=? "):
            build(name, **{f.name: value})


def test_the_modules_import_only_the_standard_library_and_nvsm_settings():
    """At module level (a method may import torch when it is called, as PoseConfig.initial_poses does)."""
    for path in sorted(CONFIGS.glob("*.py")):
        for node in ast.parse(path.read_text()).body:
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                names = [node.module]
            else:
                continue
            for n in names:
                top = n.split(".")[0]
                ok = top in sys.stdlib_module_names or n == "nvsm.settings" or n.startswith("nvsm.configs")
                assert ok, f"{path.name} imports {n}"


def test_the_shipped_yaml_files_are_mappings():
    files = sorted(CONFIGS.glob("*/*.yaml"))
    assert {p.parent.name for p in files} == {"bench", "presets"}
    for p in files:
        assert read_yaml(p), p
