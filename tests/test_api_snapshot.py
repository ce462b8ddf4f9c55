"""The public API as users call it, against a snapshot (``tests/api_snapshot.json``): ``nvsm.__all__``,
the signatures of :func:`nvsm.load_run`, :meth:`nvsm.LoadedRun.predict`, :func:`nvsm.evaluate` and
:func:`nvsm.fit` (one line per parameter: its kind, name, annotation and default) and the fields of
:class:`nvsm.PosePrediction`, what ``predict`` returns.

A change to any of them fails here with a diff of the snapshot. When the change is meant, rewrite the
snapshot (``PYTHONPATH=src python tests/test_api_snapshot.py``), commit it with the change and say in
CHANGELOG.md what users must change.
"""

from __future__ import annotations

import dataclasses
import difflib
import inspect
import json
import sys
from pathlib import Path
from typing import Any

import pytest

SNAPSHOT = Path(__file__).with_name("api_snapshot.json")


def signature_lines(fn: Any) -> list[str]:
    """``fn``'s signature, one line per parameter (``"keyword-only steps: 'int | None' = None"``) and
    one for the return annotation (annotations as written: the modules use postponed annotations)."""
    sig = inspect.signature(fn)
    lines = [f"{p.kind.description} {p}" for p in sig.parameters.values()]
    if sig.return_annotation is not inspect.Signature.empty:
        lines.append(f"returns {sig.return_annotation}")
    return lines


def public_api() -> dict[str, Any]:
    """What the snapshot records, from the package as it is now."""
    import nvsm

    return {
        "__all__": list(nvsm.__all__),
        "signatures": {
            "load_run": signature_lines(nvsm.load_run),
            "LoadedRun.predict": signature_lines(nvsm.LoadedRun.predict),
            "evaluate": signature_lines(nvsm.evaluate),
            "fit": signature_lines(nvsm.fit),
        },
        "PosePrediction": [f"{f.name}: {f.type}" for f in dataclasses.fields(nvsm.PosePrediction)],
    }


def dump(api: dict[str, Any]) -> str:
    return json.dumps(api, indent=2) + "\n"


def api_diff(recorded: dict[str, Any], now: dict[str, Any]) -> str:
    """A unified diff from the recorded API to ``now`` (empty when they are the same)."""
    return "".join(
        difflib.unified_diff(
            dump(recorded).splitlines(keepends=True),
            dump(now).splitlines(keepends=True),
            "tests/api_snapshot.json",
            "nvsm now",
        )
    )


def test_the_public_api_is_the_recorded_one():
    diff = api_diff(json.loads(SNAPSHOT.read_text()), public_api())
    if diff:
        pytest.fail(
            "the public API changed (- recorded, + now). If that is meant, rewrite the snapshot with "
            "`PYTHONPATH=src python tests/test_api_snapshot.py` and say in CHANGELOG.md what users must "
            f"change:\n{diff}",
            pytrace=False,
        )


def test_a_changed_parameter_shows_in_the_diff():
    """The diff names what changed, line by line: a renamed default, a new keyword, a dropped name."""
    recorded = public_api()
    now = json.loads(json.dumps(recorded))
    now["signatures"]["evaluate"][2] = now["signatures"]["evaluate"][2].replace("'test'", "'val'")
    now["signatures"]["fit"].insert(-1, "keyword-only seed: 'int' = 0")
    now["__all__"].remove("fit")
    diff = api_diff(recorded, now).splitlines()
    assert "-      \"positional or keyword split: 'str' = 'test'\"," in diff
    assert "+      \"positional or keyword split: 'str' = 'val'\"," in diff
    assert "+      \"keyword-only seed: 'int' = 0\"," in diff
    assert '-    "fit",' in diff
    assert api_diff(recorded, recorded) == ""


def test_signature_lines_show_kinds_defaults_and_annotations():
    def f(a, /, b: int, *args, c: str = "x", **kw) -> None: ...

    assert signature_lines(f) == [
        "positional-only a",
        "positional or keyword b: 'int'",
        "variadic positional *args",
        "keyword-only c: 'str' = 'x'",
        "variadic keyword **kw",
        "returns None",
    ]


if __name__ == "__main__":
    SNAPSHOT.write_text(dump(public_api()))
    print(f"wrote {SNAPSHOT}", file=sys.stderr)
