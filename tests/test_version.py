"""The package version (nvsm.version): one release number, the same where it is written twice."""

import re
from pathlib import Path

import nvsm
from nvsm.version import __version__

ROOT = Path(__file__).resolve().parents[1]


def test_version_is_a_release_number():
    assert re.fullmatch(r"\d+\.\d+\.\d+", __version__), __version__


def test_version_is_the_one_of_pyproject_and_of_the_package():
    # pyproject.toml's [project] table (read by a pattern: tomllib is not in Python 3.10)
    project = (ROOT / "pyproject.toml").read_text().split("[project]", 1)[1].split("\n[", 1)[0]
    assert re.search(r'^version = "([^"]+)"$', project, re.M).group(1) == __version__
    assert nvsm.__version__ is __version__
