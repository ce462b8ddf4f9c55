"""`nvsm eval --front-back` on a subset of a split: one occlusion level, or the first N photos of each view.

    python benchmarks/frontback_eval.py --run RUN --data DATA --split SPLIT [--level 0] [--per-view 50]

The same evaluation as `nvsm eval --run RUN --data DATA --split SPLIT --front-back` (the function
behind it, :func:`nvsm.train.evaluate`, with :class:`nvsm.pose.PoseConfig` ``frontback=True``), on
the records of occlusion level ``--level`` only, or on the first ``--per-view`` records of each coarse
view (the web photos are stored grouped by view, so `nvsm eval --limit` would take one view). Writes
``RUN/eval_<data>_<split>_<subset>_default_fb.json`` (``<subset>``: ``L0``, ``perview50``; ``_fbd``
with ``--diagonal``, the mirrored candidates too, as ``--front-back-diagonal``), the same
JSON as `nvsm eval`, whose rows give each image's value with the step off and on
(:func:`nvsm.frontback.annotate_predictions`).
"""

from __future__ import annotations

import argparse
import logging
from collections import defaultdict
from pathlib import Path

from nvsm.api import load_run
from nvsm.data.format import Dataset
from nvsm.evaluation import evaluate
from nvsm.io import write_json
from nvsm.pose import PoseConfig


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--run", required=True)
    ap.add_argument("--data", required=True)
    ap.add_argument("--split", default="test")
    ap.add_argument("--level", type=int, default=None, help="only the records of this occlusion level")
    ap.add_argument("--per-view", type=int, default=None, help="only the first N records of each coarse view")
    ap.add_argument("--diagonal", action="store_true", help="the mirrored candidates too (--front-back-diagonal)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    run = load_run(args.run)
    sp = Dataset(args.data).split(run.category, args.split)
    recs = list(sp.records)
    tag = "all"
    if args.level is not None:
        recs = [r for r in recs if r.occlusion_level == args.level]
        tag = f"L{args.level}"
    if args.per_view is not None:
        seen: dict[str, int] = defaultdict(int)
        keep = []
        for r in recs:
            if seen[r.viewpoint] < args.per_view:
                seen[r.viewpoint] += 1
                keep.append(r)
        recs, tag = keep, f"perview{args.per_view}"
    pc = PoseConfig(frontback=True, frontback_diagonal=args.diagonal)
    res = evaluate(run.model, sp, pc, progress=False, records=recs)
    res.update(
        {"run": str(args.run), "data": str(args.data), "split": args.split, "category": run.category, "subset": tag}
    )
    fb = "fbd" if args.diagonal else "fb"
    out = Path(args.run) / f"eval_{Path(args.data).name}_{args.split}_{tag}_default_{fb}.json"
    write_json(out, res, "evaluation")
    logging.info("wrote %s (%d images)", out, len(recs))


if __name__ == "__main__":
    main()
