"""Render-and-compare pose estimation: our default schedule against NeMo's own, on the same images.

    python benchmarks/pose.py --run RUN --data DATA [--split test] [--level 0] [--limit 100] [--out FILE]

Extracts the features of the chosen test images once (timed separately: the backbone), then runs
pose estimation with each schedule in the same process and prints one JSON object: per schedule the
accuracy (Acc@pi/6, Acc@pi/18, median error) and seconds per image with the backbone excluded,
plus the peak resident memory.
"""

from __future__ import annotations

import argparse
import sys
import time

import torch

from nvsm.data.format import Dataset
from nvsm.devices import peak_rss_mb
from nvsm.evaluation import extract_features
from nvsm.geometry import pose_error, pose_metrics
from nvsm.io import json_text
from nvsm.model import PoseModel
from nvsm.pose import PoseConfig


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--run", required=True)
    ap.add_argument("--data", required=True)
    ap.add_argument("--split", default="test")
    ap.add_argument("--level", type=int, default=0, help="occlusion level of the images")
    ap.add_argument("--limit", type=int, default=100)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    model, ck = PoseModel.load(f"{args.run}/model.pt" if not args.run.endswith(".pt") else args.run)
    split = Dataset(args.data).split(model.config.category, args.split)
    recs = [r for r in split.records if r.occlusion_level == args.level][: args.limit]
    t = time.perf_counter()
    feats = extract_features(model, split, recs, progress=False)
    t_feat = (time.perf_counter() - t) / len(recs)
    gt = torch.tensor([r.pose for r in recs])
    out = {
        "benchmark": "pose",
        "run": args.run,
        "data": args.data,
        "images": len(recs),
        "occlusion_level": args.level,
        "backbone_seconds_per_image": t_feat,
        "threads": torch.get_num_threads(),
        "schedules": {},
    }
    for name, pc in (("default", PoseConfig()), ("nemo", PoseConfig.nemo())):
        est = model.estimator(pc)
        preds = []
        t = time.perf_counter()
        for s in range(0, len(recs), pc.batch_size):
            preds.append(est(feats[s : s + pc.batch_size]).poses)
        secs = (time.perf_counter() - t) / len(recs)
        err = pose_error(torch.cat(preds), gt)
        m = pose_metrics(err).to_dict()
        out["schedules"][name] = {
            "initial_poses": pc.initial_poses().shape[0],
            "steps": pc.steps,
            "seconds_per_image": secs,
            **m,
        }
    out["peak_rss_mb"] = peak_rss_mb()
    text = json_text(out, indent=2)
    print(text)
    if args.out:
        with open(args.out, "w") as fh:
            fh.write(text + "\n")
    return out


if __name__ == "__main__":
    main(sys.argv[1:])
