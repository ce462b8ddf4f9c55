"""nvsm.io's JSON writers write strict JSON: a missing number (NaN) is null, never NaN/Infinity."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from nvsm.io import append_jsonl, json_default, json_text, read_jsonl, write_json


def strict_loads(text: str):
    def refuse(name: str):
        raise ValueError(f"not strict JSON: {name}")

    return json.loads(text, parse_constant=refuse)


MISSING = {
    "pose": [math.nan, 0.5, -math.inf, 2.0],
    "median": np.float64("nan"),
    "inf": math.inf,
    "nested": {"t": (1.0, math.nan)},
    "n": 0,
    "ok": 1.25,
    "s": "NaN",
}
NULLED = {
    "pose": [None, 0.5, None, 2.0],
    "median": None,
    "inf": None,
    "nested": {"t": [1.0, None]},
    "n": 0,
    "ok": 1.25,
    "s": "NaN",
}


def test_json_text_writes_missing_numbers_as_null():
    with pytest.raises(ValueError):
        strict_loads(json.dumps(MISSING))  # what the project wrote before
    assert strict_loads(json_text(MISSING)) == NULLED
    assert strict_loads(json_text(MISSING, indent=2, sort_keys=True)) == NULLED


def test_json_text_is_json_dumps_for_finite_values():
    obj = {"b": [1.0, 2, None, True, "x"], "a": {"c": 1e-300, "d": -0.0}}
    for kw in ({}, {"indent": 2}, {"indent": 1, "sort_keys": True}):
        assert json_text(obj, **kw) == json.dumps(obj, **kw)
    assert json_text({"p": Path("a/b")}, default=json_default) == '{"p": "a/b"}'
    with pytest.raises(TypeError):
        json_text({"p": Path("a/b")})


def test_files_and_lines_are_strict(tmp_path):
    write_json(tmp_path / "m.json", MISSING, "metrics")
    text = (tmp_path / "m.json").read_text()
    assert text.endswith("}\n") and strict_loads(text) == NULLED
    append_jsonl(tmp_path / "log.jsonl", {"loss": math.nan, "step": 1})
    append_jsonl(tmp_path / "log.jsonl", {"loss": 0.5, "step": 2})
    lines = (tmp_path / "log.jsonl").read_text().splitlines()
    assert [strict_loads(x) for x in lines] == [{"loss": None, "step": 1}, {"loss": 0.5, "step": 2}]
    assert read_jsonl(tmp_path / "log.jsonl")[0]["loss"] is None
