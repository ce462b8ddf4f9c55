"""Typed, validated settings (nvsm.settings) on a toy configuration class: what :func:`validate`
accepts, turns into tuples and refuses (naming the field), the sections and defaults, YAML and
merging, and the command-line options built from the class."""

from __future__ import annotations

import argparse
from dataclasses import dataclass, fields

import pytest

from nvsm.settings import (
    add_arguments,
    add_override_arguments,
    defaults_of,
    given_options,
    merge,
    read_yaml,
    section_fields,
    setting,
    validate,
)


@dataclass
class Toy:
    data: str = setting(help="the dataset folder", section="data")
    lr: float = setting(0.01, "learning rate, 100% of it", section="optimisation", low=0.0, low_open=True)
    steps: int = setting(10, "steps", section="optimisation", low=1, high=1000)
    backend: str = setting("torch", "rasteriser", section="model", choices=("torch", "gl"))
    levels: tuple[int, ...] = setting(default_factory=lambda: (0, 1), help="levels", section="data", low=0, high=3)
    limit: int | None = setting(None, "at most this many (default {default})", section="data", low=1)
    amp: bool = setting(False, "mixed precision", section="model")
    hidden: int = setting(3, "not on the command line", section="model", cli=False)
    method: str = "nemo"  # no section: not a setting of a run file

    def __post_init__(self) -> None:
        validate(self)


def test_validate_accepts_converts_and_keeps():
    t = Toy(data="d", levels=[2, 3], lr=1, limit=None)
    assert t.levels == (2, 3) and isinstance(t.levels, tuple)  # a list from YAML becomes the tuple
    assert t.lr == 1 and Toy(data="d", limit=5).limit == 5


@pytest.mark.parametrize(
    ("kw", "message"),
    [
        ({"lr": "fast"}, "Toy.lr: expected a number, got 'fast'"),
        ({"lr": 0.0}, "Toy.lr: must be > 0.0, got 0.0"),
        ({"lr": float("nan")}, "Toy.lr: must be a finite number"),
        ({"steps": True}, "Toy.steps: expected a whole number, got True"),
        ({"steps": 1001}, "Toy.steps: must be <= 1000, got 1001"),
        ({"steps": 0}, "Toy.steps: must be >= 1, got 0"),
        ({"backend": "vulkan"}, r"Toy.backend: must be one of \['torch', 'gl'\], got 'vulkan'"),
        ({"levels": "0 1"}, "Toy.levels: expected a list, got '0 1'"),
        ({"levels": [0, 4]}, r"Toy.levels\[1\]: must be <= 3, got 4"),
        ({"limit": 0}, "Toy.limit: must be >= 1, got 0"),
        ({"amp": 1}, "Toy.amp: expected true or false, got 1"),
        ({"data": 3}, "Toy.data: expected a string, got 3"),
    ],
)
def test_validate_names_the_first_wrong_field(kw, message):
    with pytest.raises(ValueError, match=message):
        Toy(**{"data": "d", **kw})


def test_sections_and_defaults_come_from_the_class():
    sections = {sec: [f.name for f in fs] for sec, fs in section_fields(Toy).items()}
    assert sections == {
        "data": ["data", "levels", "limit"],
        "optimisation": ["lr", "steps"],
        "model": ["backend", "amp", "hidden"],
    }
    d = defaults_of(Toy)
    assert "data" not in d and d["levels"] == (0, 1) and d["method"] == "nemo" and d["limit"] is None
    assert len(d) == len(fields(Toy)) - 1


def test_merge_is_by_section_and_read_yaml_refuses_what_is_no_mapping(tmp_path):
    base = {"model": {"dim": 16, "backend": "torch"}, "seed": 0}
    assert merge(base, {"model": {"dim": 32}, "seed": 1}) == {"model": {"dim": 32, "backend": "torch"}, "seed": 1}
    assert base["model"]["dim"] == 16  # not changed in place
    assert merge({"a": 1}, {"a": {"b": 2}}) == {"a": {"b": 2}}
    (tmp_path / "a.yaml").write_text("model:\n  dim: 16\n")
    assert read_yaml(tmp_path / "a.yaml") == {"model": {"dim": 16}}
    (tmp_path / "empty.yaml").write_text("")
    assert read_yaml(tmp_path / "empty.yaml") == {}
    (tmp_path / "list.yaml").write_text("- 1\n")
    with pytest.raises(ValueError, match="list.yaml: expected a mapping of sections, got list"):
        read_yaml(tmp_path / "list.yaml")
    (tmp_path / "bad.yaml").write_text("a: [1\n")
    with pytest.raises(ValueError, match="bad.yaml: not valid YAML"):
        read_yaml(tmp_path / "bad.yaml")
    with pytest.raises(ValueError, match="missing.yaml: cannot read"):
        read_yaml(tmp_path / "missing.yaml")


def parser_for_toy() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="toy", exit_on_error=False)
    add_arguments(parser, Toy, {"model": "the model"})
    return parser


def test_options_given_land_by_section_and_the_others_stay_out():
    parser = parser_for_toy()
    ns = parser.parse_args(["--lr", "0.5", "--levels", "1", "2", "--no-amp", "--limit", "none"])
    assert given_options(ns) == {
        "optimisation": {"lr": 0.5},
        "data": {"levels": [1, 2], "limit": None},
        "model": {"amp": False},
    }
    assert given_options(parser.parse_args([])) == {}
    text = parser.format_help()
    assert "--data DATA" in text and "(required unless in --config)" in text
    assert "100% of it (default: 0.01)" in text and "--backend {torch,gl}" in text and "(default: 0 1)" in text
    assert "--hidden" not in text and "--method" not in text


@pytest.mark.parametrize(
    ("argv", "message"), [(["--steps", "0"], "must be >= 1"), (["--lr", "x"], "expected a number")]
)
def test_a_bad_option_value_is_refused_by_the_rules_of_the_field(argv, message):
    with pytest.raises(argparse.ArgumentError, match=message):
        parser_for_toy().parse_args(argv)


def test_override_arguments():
    parser = argparse.ArgumentParser(exit_on_error=False)
    add_override_arguments(parser, Toy, ("limit", "amp", "steps"))
    assert vars(parser.parse_args([])) == {"limit": None, "amp": False, "steps": None}
    assert vars(parser.parse_args(["--amp", "--steps", "5"])) == {"limit": None, "amp": True, "steps": 5}
    assert "at most this many (default none)" in parser.format_help()
    with pytest.raises(ValueError, match="Toy has no setting 'speed'"):
        add_override_arguments(argparse.ArgumentParser(), Toy, ("speed",))
