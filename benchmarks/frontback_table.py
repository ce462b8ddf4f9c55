"""The mesh and front/back table of docs/real-photos.md, from front/back evaluations' JSON.

    python benchmarks/frontback_table.py RUN [RUN ...]

For each run folder, reads the JSON that `nvsm eval ... --front-back` and
`benchmarks/frontback_eval.py` wrote there and prints markdown rows: the step off (each image's
value before the decision, which the JSON records: `error_deg_before_frontback`,
`viewpoint_before_frontback`; the same as a plain `nvsm eval`), on, and, where those files exist
(`..._fbd.json`), on with the mirrored candidates (`--front-back-diagonal`). Columns:

- rendered L0 and unseen models L0: Acc@pi/6 and the share of images more than 150 degrees off, of
  `eval_synth_test_L0_default_fb.json` and `eval_synth-unseen_test_L0_default_fb.json`;
- KITTI: the same on the cars at occlusion 0 of `eval_kitti_dev_cars_train_default_fb.json` and
  `eval_kitti_dev_cars_test_default_fb.json` together (42 of the 89 cars of /work/data/kitti_dev_cars);
- web: the 8-bin viewpoint accuracy and the share read in the opposite bin of
  `eval_real_photos_test_perview50_default_fb.json` (204 photos: the first 50 of each common view and
  the 4 of the rare views), and its full-set estimate: the per-view accuracies weighted by the
  split's view counts (1225 photos: front 186, front_left 430, rear_left 408, rear 197).
"""

from __future__ import annotations

import json
import sys
from collections import Counter
from pathlib import Path

from nvsm.data.format import Dataset
from nvsm.metrics import VIEWPOINTS


def _pose_cells(files: list[Path], on: bool) -> str:
    rows = []
    for f in files:
        if not f.is_file():
            return "-"
        rows += [p for p in json.loads(f.read_text())["predictions"] if p["occlusion_level"] == 0]
    key = "error_deg"
    err = [p[key] if on else p.get("error_deg_before_frontback", p[key]) for p in rows if p[key] is not None]
    if not err:
        return "-"
    acc = 100.0 * sum(e < 30.0 for e in err) / len(err)
    flip = 100.0 * sum(e > 150.0 for e in err) / len(err)
    return f"{acc:.1f} / {flip:.1f} (n={len(err)})"


def _web_cell(f: Path, on: bool) -> str:
    """8-bin accuracy / opposite share on the subset, and the accuracy re-weighted to the full split's
    view counts (the subset's per-view accuracies weighted by the counts of the split it came from)."""
    if not f.is_file():
        return "-"
    res = json.loads(f.read_text())
    rows = [p for p in res["predictions"] if p.get("label") == "viewpoint"]
    got = [
        p["predicted_viewpoint"] if on else p.get("viewpoint_before_frontback", p["predicted_viewpoint"]) for p in rows
    ]
    want = [p["viewpoint"] for p in rows]
    hit = [g == w for g, w in zip(got, want)]
    opp = [g is not None and VIEWPOINTS.index(g) == (VIEWPOINTS.index(w) + 4) % 8 for g, w in zip(got, want)]
    ds = Dataset(res["data"])
    cat = res.get("category") or ds.categories[0]
    full = Counter(r.viewpoint for r in ds.split(cat, res["split"]).records)
    per_view = {v: sum(h for h, w in zip(hit, want) if w == v) / sum(w == v for w in want) for v in set(want)}
    est = sum(per_view[v] * full[v] for v in per_view) / sum(full[v] for v in per_view)
    return f"{100 * sum(hit) / len(rows):.1f} / {100 * sum(opp) / len(rows):.1f} (full-set estimate {100 * est:.1f})"


def main(runs: list[str]) -> None:
    print(
        "| run | front/back step | rendered L0: Acc@pi/6 / >150 deg | unseen models L0 | KITTI occ. 0 "
        "| web: 8-bin / opposite |"
    )
    print("|---|---|---|---|---|---|")
    for run in runs:
        r = Path(run)
        for tag, name in (("fb", "--front-back"), ("fbd", "--front-back-diagonal")):
            synth = r / f"eval_synth_test_L0_default_{tag}.json"
            unseen = r / f"eval_synth-unseen_test_L0_default_{tag}.json"
            kitti = [r / f"eval_kitti_dev_cars_{s}_default_{tag}.json" for s in ("train", "test")]
            web = r / f"eval_real_photos_test_perview50_default_{tag}.json"
            if not any(f.is_file() for f in [synth, unseen, web, *kitti]):
                continue
            for on, step in ((False, "off"), (True, name)) if tag == "fb" else ((True, name),):
                cells = [_pose_cells([synth], on), _pose_cells([unseen], on), _pose_cells(kitti, on)]
                print(f"| {r.name} | {step} | " + " | ".join([*cells, _web_cell(web, on)]) + " |")


if __name__ == "__main__":
    main(sys.argv[1:])
