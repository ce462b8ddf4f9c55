"""NVSM's first pseudo-labelling round with ImageNet features: which trunk strides match poses best.

    python benchmarks/first_round.py --data DATA --category CAT [--shots 7] [--seed 0]
        [--strides 8,16 16,32 ...] [--range 10] [--out FILE]

Round 1 of :func:`nvsm.nvsm.train_nvsm`'s E-step through :class:`nvsm.nvsm.EStep`'s steps, without
training: the labelled images (the few-shot split of ``--shots`` with ``--seed``, mirrored as NVSM
does) give the cuboid's features,
views are synthesized within ``--range`` degrees of azimuth of them (NVSMConfig's elevation
offsets), every unlabelled image of the training split is matched, and the calibrated threshold
(tau 0.9, NVSMConfig's defaults) selects pseudo-labels. Per stride set it prints, against the ground
truth that training never uses: the share of the whole pool whose best match lies within pi/6, the
number of pseudo-labels and their share within pi/6 (before the render-and-compare refinement
that train_nvsm adds), and the precision of the 25 / 50 / 100 best-scoring images. One JSON
object; ``--out`` also writes it to a file.
"""

from __future__ import annotations

import argparse
import math
import time

import torch

from nvsm.data.format import Dataset
from nvsm.geometry import pose_error
from nvsm.io import json_text, write_json
from nvsm.model import PoseModel
from nvsm.nvsm import EStep, NVSMConfig, anchor_views
from nvsm.train import PoseImages, TrainConfig, extract, model_config_for, select_records


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--category", required=True)
    ap.add_argument("--shots", type=int, default=7)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--strides", nargs="+", default=["8,16", "16,32"], help="stride sets, each comma-separated (8, 16, 32)"
    )
    ap.add_argument(
        "--range", type=float, default=10.0, help="azimuth half-range of the synthesized views, degrees (round 1: 10)"
    )
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    ncfg = NVSMConfig()
    cfg = TrainConfig(data=args.data, category=args.category, shots=args.shots, split_seed=args.seed)
    ds = Dataset(args.data)
    split = ds.split(args.category, "train")
    anchors = select_records(split, args.shots, args.seed)
    ids = {r.id for r in anchors}
    pool = [r for r in split.records if r.id not in ids]
    model = PoseModel(model_config_for(cfg, ds, split), pretrained=True).eval()
    es = EStep(ncfg, model.mesh, model.crop_camera(), model.stride, model.vertices, model.faces)
    poses, principal = anchor_views(anchors, ncfg.flip_anchors)
    syn, _ = es.views(poses, args.range)
    gt = torch.tensor([r.pose for r in pool], dtype=torch.float64)
    a_data, p_data = PoseImages(split, anchors), PoseImages(split, pool)
    out = {
        "data": args.data,
        "category": args.category,
        "shots": args.shots,
        "seed": args.seed,
        "range_deg": args.range,
        "pool": len(pool),
        "views": int(syn.shape[0]),
        "backbone": cfg.backbone,
        "variants": {},
    }
    for spec in args.strides:
        strides = tuple(int(x) for x in spec.split(","))
        t0 = time.perf_counter()

        def fn(x, strides=strides):
            with torch.no_grad():
                return model.backbone.pretrained_features(x, strides)

        fa = extract(fn, a_data)
        if ncfg.flip_anchors:
            fa = torch.cat([fa, extract(fn, a_data, flip=True)])
        fp = extract(fn, p_data)
        sigma, _ = es.mesh_features(fa, poses, principal)
        scores = es.match(sigma, syn, fp)
        best = scores.max(0).values
        pl = es.select(scores, syn, es.calibrate(scores))
        err = pose_error(syn[scores.argmax(0)].double(), gt)
        ok = err < math.pi / 6
        order = torch.argsort(best, descending=True)
        out["variants"][spec] = {
            "channels": int(fp.shape[1]),
            "pool_best_match_acc_pi_6": round(float(ok.double().mean()), 4),
            "pool_best_match_front_back": round(float((err > math.radians(150)).double().mean()), 4),
            "n_pseudo": len(pl),
            "pseudo_acc_pi_6": round(float(ok[pl.index].double().mean()), 4) if len(pl) else None,
            "top_k_acc_pi_6": {
                k: round(float(ok[order[:k]].double().mean()), 4) for k in (25, 50, 100) if k <= len(pool)
            },
            "seconds": round(time.perf_counter() - t0, 1),
        }
    print(json_text(out, indent=1))
    if args.out:
        write_json(args.out, out, "result", indent=1)
    return out


if __name__ == "__main__":
    main()
