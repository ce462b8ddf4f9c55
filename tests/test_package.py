"""``import nvsm`` is light: the API (and torch) load on first use of one of its names (PEP 562)."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"


def run_python(code: str) -> subprocess.CompletedProcess:
    """``code`` in a fresh interpreter (nothing imported yet) with this checkout's ``src`` first on the path."""
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        capture_output=True,
        text=True,
        env={**os.environ, "PYTHONPATH": str(SRC)},
        timeout=300,
    )


def test_import_nvsm_loads_neither_torch_nor_the_api():
    res = run_python("""
        import sys
        import nvsm
        assert nvsm.__version__, nvsm.__version__
        heavy = sorted(m for m in ("torch", "numpy", "PIL", "nvsm.api", "nvsm.model") if m in sys.modules)
        assert not heavy, heavy
        assert set(nvsm.__all__) <= set(dir(nvsm)), dir(nvsm)
        print("ok")
    """)
    assert res.returncode == 0 and res.stdout.strip() == "ok", res.stderr


def test_api_names_load_on_first_use():
    res = run_python("""
        import sys
        from nvsm import load_run
        import nvsm
        import nvsm.api
        assert "torch" in sys.modules
        assert load_run is nvsm.api.load_run and nvsm.load_run is nvsm.api.load_run
        assert nvsm.evaluate is nvsm.api.evaluate
        from nvsm import *
        assert LoadedRun is nvsm.api.LoadedRun and PosePrediction is nvsm.api.PosePrediction
        try:
            nvsm.no_such_name
        except AttributeError as exc:
            assert "no_such_name" in str(exc), exc
        else:
            raise AssertionError("nvsm.no_such_name did not raise")
        print("ok")
    """)
    assert res.returncode == 0 and res.stdout.strip() == "ok", res.stderr
