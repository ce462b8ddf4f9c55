"""The documentation reads as pages for users, and commands keep what they write to their run folders.

- ``docs/*.md``, ``README.md`` and ``CHANGELOG.md`` name no issue numbers and tell no development
  diary (sessions, "we"), and every relative link in them points at a file of the repository;
- no module of ``src/nvsm`` writes into a ``docs/`` folder or looks for a ``../shared`` folder:
  shared data come from a flag or ``$NVSM_SHARED``.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = sorted((ROOT / "docs").glob("*.md")) + [ROOT / "README.md", ROOT / "CHANGELOG.md"]
PAGE_IDS = [str(p.relative_to(ROOT)) for p in PAGES]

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
