"""The documentation reads as pages for users, and commands keep what they write to their run folders.

- ``docs/*.md``, ``README.md`` and ``CHANGELOG.md`` name no issue numbers and tell no development
  diary (sessions, "we"), and every relative link in them points at a file of the repository;
- every dotted name ``nvsm.x.y`` that ``docs/*.md`` and ``README.md`` write in backticks imports
  (a module, or an attribute of one), and every ``--flag`` of their ``nvsm`` command lines is an
  option of that command (its ``argparse`` parser, as ``nvsm CMD --help`` shows it);
- no module of ``src/nvsm`` writes into a ``docs/`` folder or looks for a ``../shared`` folder:
  shared data come from a flag or ``$NVSM_SHARED``.
"""

from __future__ import annotations

import argparse
import functools
import importlib
import re
import shlex
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = sorted((ROOT / "docs").glob("*.md")) + [ROOT / "README.md", ROOT / "CHANGELOG.md"]
PAGE_IDS = [str(p.relative_to(ROOT)) for p in PAGES]
DOCS = sorted((ROOT / "docs").glob("*.md")) + [ROOT / "README.md"]
DOC_IDS = [str(p.relative_to(ROOT)) for p in DOCS]
FILE_SUFFIXES = {"py", "md", "yaml", "yml", "json", "jsonl", "pt", "html", "txt", "png", "csv"}

DIARY = {
    "an issue number": r"\bissues? ?#?\d+|(?<![\w&/])#\d+\b",
    "a session": r"\b(?:previous|this|last|next|earlier|later) session\b",
    "'we' or 'our'": r"\b(?:we|our)\b",
    "a wall-clock story": r"\bwall[- ]clock\b",
}

SOURCE_RULES = {
    "a path into docs/": r"""["']docs(?:/[^"'\s]*)?["']""",
    "a ../shared default": r"""\.\./shared|/\s*["']shared["']""",
}


def prose(page: Path) -> str:
    """The page without its fenced code blocks (commands and code may name anything)."""
    return re.sub(r"^```.*?^```", "", page.read_text(), flags=re.S | re.M)


def offences(text: str, rules: dict[str, str]) -> list[str]:
    """``"line N: <rule>: <match>"`` for every match of a rule in ``text``."""
    found = []
    for name, pattern in rules.items():
        for m in re.finditer(pattern, text, flags=re.I):
            found.append(f"line {text.count(chr(10), 0, m.start()) + 1}: {name}: {m.group(0)!r}")
    return found


def test_the_rules_catch_what_they_are_for():
    diary = "As issue 25 asked, the previous session measured it; we re-ran it (see #17)."
    assert [f.split(": ")[1] for f in offences(diary, DIARY)] == [
        "an issue number",
        "an issue number",
        "a session",
        "'we' or 'our'",
    ]
    clean = "Runs resume (`nvsm train` again); record 12 of issue.jsonl, colour #1f77b4, a SLURM session."
    assert offences(clean, DIARY) == []
    code = 'write_text(Path("docs/results-real.md"), t)\nroot = repo.parent / "shared"\nx = "../shared/data"'
    assert [f.split(": ")[1] for f in offences(code, SOURCE_RULES)] == [
        "a path into docs/",
        "a ../shared default",
        "a ../shared default",
    ]
    assert offences('help="see docs/data.md"', SOURCE_RULES) == []


@pytest.mark.parametrize("page", PAGES, ids=PAGE_IDS)
def test_pages_tell_no_diary(page):
    assert offences(prose(page), DIARY) == []


@pytest.mark.parametrize("page", PAGES, ids=PAGE_IDS)
def test_relative_links_point_at_files(page):
    broken = []
    for m in re.finditer(r"\]\(([^)\s]+)\)", prose(page)):
        path = m.group(1).partition("#")[0]
        if path and not re.match(r"[a-z][a-z0-9+.-]*:", path) and not (page.parent / path).exists():
            broken.append(m.group(1))
    assert broken == []


def test_sources_write_no_docs_and_name_no_shared_folder():
    found = {
        str(p.relative_to(ROOT)): offences(p.read_text(), SOURCE_RULES) for p in sorted((ROOT / "src").rglob("*.py"))
    }
    assert {k: v for k, v in found.items() if v} == {}


def dotted_names(text: str) -> list[str]:
    """The ``nvsm.x[.y...]`` names that open an inline code span of ``text``'s prose (``nvsm.fit(...)``
    gives ``nvsm.fit``); file names (``nvsm.py``) are left out."""
    names = re.findall(r"`(nvsm(?:\.[A-Za-z_]\w*)+)", re.sub(r"^```.*?^```", "", text, flags=re.S | re.M))
    return [n for n in names if n.rsplit(".", 1)[1] not in FILE_SUFFIXES]


def resolves(name: str) -> bool:
    """Whether ``name`` is a module or an attribute (a dataclass field included) of its longest
    importable prefix."""
    parts = name.split(".")
    for i in range(len(parts), 0, -1):
        module = ".".join(parts[:i])
        try:
            obj = importlib.import_module(module)
        except ModuleNotFoundError as exc:
            if exc.name is not None and not module.startswith(exc.name):
                raise  # the module exists; something it imports is missing
            continue
        for attr in parts[i:]:
            if not hasattr(obj, attr) and attr not in getattr(obj, "__dataclass_fields__", {}):
                return False
            obj = getattr(obj, attr, None)
        return True
    return False


def command_lines(text: str) -> list[str]:
    """The ``nvsm`` command lines of ``text`` without ``nvsm`` (``train --method nvsm ...``): the
    lines of its code blocks that run ``nvsm`` (``python -m nvsm``, ``torchrun ... -m nvsm``,
    ``VAR=x nvsm``; continued lines joined) and its inline code spans that start with ``nvsm``."""
    lines = [
        ln
        for b in re.findall(r"^```[^\n]*\n(.*?)^```", text, flags=re.S | re.M)
        for ln in b.replace("\\\n", " ").splitlines()
    ]
    lines += re.findall(r"`([^`\n]+)`", re.sub(r"^```.*?^```", "", text, flags=re.S | re.M))
    start = re.compile(r"(?:\$ )?(?:[A-Z_]+=\S* )*(?:python -m |torchrun .*?-m )?nvsm ([a-z][\w-]*(?:\s.*)?)$")
    return [m.group(1) for m in map(start.match, (ln.strip() for ln in lines)) if m]


@functools.cache
def nvsm_parser() -> argparse.ArgumentParser:
    from nvsm.cli import build_parser

    return build_parser()


def unknown_flags(command: str) -> list[str]:
    """The ``--flags`` of ``command`` (a command line without ``nvsm``) that its (sub)command does not
    take; ``["no command X"]`` for an unknown command. Brackets of a synopsis (``[--detect]``) and
    ``=value`` are left out of a flag."""
    try:
        tokens = shlex.split(command, comments=True)
    except ValueError:  # an unbalanced quote in a synopsis
        tokens = command.split()
    root = parser = nvsm_parser()
    i = 0
    while i < len(tokens):
        sub = next((a for a in parser._actions if isinstance(a, argparse._SubParsersAction)), None)
        if sub is None or tokens[i] not in sub.choices:
            break
        parser, i = sub.choices[tokens[i]], i + 1
    if parser is root:
        return [f"no command {tokens[0]!r}" if tokens else "no command"]
    flags = [t.lstrip("[(").split("=")[0].rstrip("]),.;:") for t in tokens[i:]]
    return [f for f in flags if f.startswith("--") and len(f) > 2 and f not in parser._option_string_actions]


def test_the_name_and_flag_checks_catch_what_they_are_for():
    text = "`nvsm.engine.Engine`, `nvsm.fit(cfg, out)`, `nvsm.train.RunDir`, `nvsm.nope.x`, `nvsm.py`, `nvsm`."
    assert dotted_names(text) == ["nvsm.engine.Engine", "nvsm.fit", "nvsm.train.RunDir", "nvsm.nope.x"]
    assert [resolves(n) for n in dotted_names(text)] == [True, True, False, False]
    assert resolves("nvsm.nvsm.NVSMConfig.tau") and resolves("nvsm.methods.Method.configs")
    page = (
        "```bash\nnvsm train --data d \\\n  --nope 1 --out r\n```\nthen `nvsm eval --run r [--limit N]` or `nvsm fly`"
    )
    assert [" ".join(c.split()) for c in command_lines(page)] == [
        "train --data d --nope 1 --out r",
        "eval --run r [--limit N]",
        "fly",
    ]
    assert [unknown_flags(c) for c in command_lines(page)] == [["--nope"], [], ["no command 'fly'"]]
    assert unknown_flags("data synth --out d --train=3") == [] and unknown_flags("data synth --n-train 3") == [
        "--n-train"
    ]


@pytest.mark.parametrize("page", DOCS, ids=DOC_IDS)
def test_dotted_names_import(page):
    assert sorted({n for n in dotted_names(page.read_text()) if not resolves(n)}) == []


@pytest.mark.parametrize("page", DOCS, ids=DOC_IDS)
def test_command_flags_exist(page):
    bad = {c: f for c in command_lines(page.read_text()) if (f := unknown_flags(c))}
    assert bad == {}
