import json
import platform

import torch

import nvsm
from nvsm.cli import main


def test_smoke_run_end_to_end(tmp_path, capsys):
    rc = main(["smoke", "--out", str(tmp_path), "--steps", "60", "--skip-data"])
    assert rc == 0
    report = json.loads((tmp_path / "smoke.json").read_text())
    assert report["pose_recovery"]["final_error_deg"] < 2.0
    assert report["pose_recovery"]["initial_error_deg"] > report["pose_recovery"]["final_error_deg"]
    assert (tmp_path / "smoke_views.png").stat().st_size > 1000
    assert len(report["visible_vertices_per_view"]) == 8


def test_info(capsys):
    assert main(["info"]) == 0
    info = json.loads(capsys.readouterr().out)
    # it reports the interpreter and torch that run it, whichever versions they are (no pin)
    assert info["torch"] == torch.__version__ and info["python"] == platform.python_version()
    assert info["nvsm"] == nvsm.__version__ and info["torch_threads"] == torch.get_num_threads()
    assert info["cuda_available"] == torch.cuda.is_available()
    # exactly one of a renderer name and the reason there is none
    assert (info["gl_renderer"] is None) == (not info["gl_backend"])
    assert (info["gl_error"] is None) == info["gl_backend"]
