import json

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
    assert info["torch"].startswith("2.14.1")
