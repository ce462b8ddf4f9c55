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


def test_demo_and_protocol_settings_check_their_fields_and_write_the_command_line_of_what_differs():
    """nvsm.configs.demo.DemoSettings and nvsm.configs.kitti_protocol.ProtocolSettings (the run settings of
    `nvsm demo` and `nvsm kitti-protocol`, one default each): validated when built, naming the field;
    the default settings' command line is the bare command, and each setting that differs is named."""
    from nvsm.configs.demo import DEMO_OUT, DemoSettings, demo_data
    from nvsm.configs.kitti_protocol import METHODS, PROFILE_NAMES, SHOTS, ProtocolSettings

    s = DemoSettings()
    assert s.command() == "nvsm demo" and DemoSettings(real=True).command() == "nvsm demo --real"
    assert (s.out_dir, DemoSettings(real=True).out_dir) == (Path(DEMO_OUT[False]), Path(DEMO_OUT[True]))
    assert s.data_dir() == Path(demo_data("default")) and s.data_dir("tiny") == Path(demo_data("tiny"))
    quick = DemoSettings(real=True, quick=True)
    assert (quick.profile, quick.data_dir()) == ("quick", Path(demo_data("quick", real=True)))
    # the defaults written out are no option; the real demo's command names its seed too
    assert DemoSettings(out=DEMO_OUT[False], data=demo_data("default"), shots=7, seed=0, device="cpu").command() == (
        "nvsm demo"
    )
    real = DemoSettings(real=True, quick=True, real_pool="p", out="o", data="d", seed=2, shots=3)  # shots: unused
    assert real.command() == "nvsm demo --real --quick --real-pool p --out o --data d --seed 2"
    assert DemoSettings.given(out=Path("o"), shots=None, quick=None) == DemoSettings(out="o")
    assert DemoSettings(category="boat").command("tiny") == "nvsm demo (category 'boat', profile 'tiny' from Python)"
    for bad, msg in (({"shots": 0}, r"^DemoSettings\.shots: must be >= 1"), ({"seed": "1"}, "expected a whole")):
        with pytest.raises(ValueError, match=msg):
            DemoSettings(**bad)
    p = ProtocolSettings()
    assert (p.shots, p.methods, p.extra_labelled, p.profile, p.seed) == (SHOTS, METHODS, (), "default", 0)
    assert p.profile in PROFILE_NAMES
    for bad, msg in (
        ({"methods": ("gene",)}, r"^ProtocolSettings\.methods\[0\]: must be one of"),
        ({"shots": (0,)}, ">= 1"),
    ):
        with pytest.raises(ValueError, match=msg):
            ProtocolSettings(**bad)


def test_demo_synth_config_builds_the_benchmark_for_default_only():
    """A demo that finds no data builds, in its profile's folder (nvsm.configs.demo.demo_data), the
    whole rendered benchmark for `default` (that folder is data/synth, nvsm data synth's) and a small
    set of its category for every other profile (quick, a test's tiny one), never the benchmark."""
    from nvsm.configs.demo import RENDERED_DATA, demo_data, demo_synth_config
    from nvsm.configs.synth import SynthConfig

    assert demo_synth_config("default", "car", 12, 2) == SynthConfig() and demo_data("default") == RENDERED_DATA
    for name in ("quick", "tiny"):
        assert demo_synth_config(name, "boat", 12, 2) == SynthConfig(categories=("boat",), n_train=12, n_test=2)
        assert demo_data(name) != RENDERED_DATA != demo_data(name, real=True)
