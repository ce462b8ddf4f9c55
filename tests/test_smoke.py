"""``nvsm smoke`` (nvsm.smoke): its pass/fail rule on hand-made reports, and a short run (40
render-and-compare steps, no data set built: ``nvsm data synth`` has its own tests) whose numbers
have known reasons: the start is the best of 12 azimuths (30 degrees for the true 40), the symmetric
cuboid shows as many vertices from behind as from the front, and the two backends, where both run,
agree."""

from __future__ import annotations

import json
import math

from nvsm.geometry import make_poses, pose_error
from nvsm.smoke import run_smoke, smoke_ok


def report(final_deg: float, mismatch: float | None = None) -> dict:
    r = {"pose_recovery": {"final_error_deg": final_deg}}
    if mismatch is not None:
        r["agreement"] = {"coverage_mismatch_fraction": mismatch}
    return r


def test_smoke_ok_needs_the_pose_within_2_degrees_and_the_backends_to_agree():
    assert smoke_ok(report(1.9)) and smoke_ok(report(0.1, 0.004))
    assert not smoke_ok(report(2.0)) and not smoke_ok(report(0.1, 0.005))


def test_a_short_smoke_run_recovers_the_pose_and_writes_its_report(tmp_path):
    r = run_smoke(tmp_path, steps=40, skip_data=True)
    assert smoke_ok(r), r
    gt = make_poses(math.radians(40), math.radians(15), math.radians(5), 5.0)
    start = make_poses(math.radians(30), math.radians(10), 0.0, 5.0)  # the nearest of the 12 azimuths
    rec = r["pose_recovery"]
    assert math.isclose(rec["initial_error_deg"], math.degrees(pose_error(start, gt).item()), rel_tol=1e-6)
    assert rec["final_error_deg"] < rec["initial_error_deg"] / 5 and rec["steps"] == 40
    assert rec["backend"] == r["backends"][-1] and r["backends"][0] == "torch"
    seen = r["visible_vertices_per_view"]  # 8 azimuths 45 degrees apart: view k and k + 4 face each other
    assert len(seen) == 8 and seen[:4] == seen[4:] and seen[0] < seen[2]  # the front shows less than the side
    if "gl" in r["backends"]:
        assert r["agreement"]["coverage_mismatch_fraction"] < 0.005
    assert "data" not in r
    assert json.loads((tmp_path / "smoke.json").read_text())["pose_recovery"] == rec
    assert (tmp_path / "smoke_views.png").stat().st_size > 0
