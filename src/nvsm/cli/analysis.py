"""``nvsm analyse matching|pca``: the paper's analyses of a run's features (the commands' options;
each command imports what it runs when it runs)."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from nvsm.configs.nvsm import REGIONS, NVSMConfig

log = logging.getLogger("nvsm")


def cmd_analyse_matching(args: argparse.Namespace) -> int:
    from nvsm.analysis import matching_quality, plot_matching
    from nvsm.data.format import Dataset
    from nvsm.io import json_text, write_json
    from nvsm.model import PoseModel
    from nvsm.train import TrainConfig, model_config_for

    ds = Dataset(args.data)
    split = ds.split(args.category, args.split)
    mcfg = model_config_for(TrainConfig(data=args.data, category=args.category), ds, ds.split(args.category, "train"))
    fresh = PoseModel(mcfg).eval()
    feats = {"ImageNet features": fresh.backbone.pretrained_features}
    for run in args.runs:
        m, ck = _load_run(run, category=args.category)
        feats[f"{ck['method']} ({Path(run).name})"] = m.eval().features
    recs = [r for r in split.records if r.occlusion_level == args.level]
    res = matching_quality(
        feats,
        split,
        fresh.mesh,
        fresh.crop_camera(),
        records=recs,
        n_anchors=args.anchors,
        top=args.top,
        region=args.region,
        seed=args.seed,
        progress=not args.no_progress,
    )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "matching.json", res, "matching report")
    plot_matching(res, out / "matching.png")
    print(
        json_text(
            {
                "offsets_deg": res["offsets_deg"],
                "curves": {k: [round(v, 1) for v in vs] for k, vs in res["curves"].items()},
            },
            indent=1,
        )
    )
    log.info("wrote %s/matching.json and matching.png", out)
    return 0


def cmd_analyse_pca(args: argparse.Namespace) -> int:
    from nvsm.analysis import pca_figure
    from nvsm.data.format import Dataset

    model, _ = _load_run(args.run)
    split = Dataset(args.data).split(model.config.category, args.split)
    recs = [r for r in split.records if r.occlusion_level == 0][: args.n]
    path = pca_figure(model, split, recs, args.out)
    log.info("wrote %s", path)
    return 0


def _load_run(run: str, category: str | None = None):
    from nvsm.model import PoseModel

    path = Path(run)
    ck = path / "model.pt" if path.is_dir() else path
    if not ck.exists():
        raise ValueError(
            f"{run}: no model.pt (is the run finished? nvsm train writes it at the end)"
            if path.is_dir()
            else f"{run}: not found; give a run folder or its model.pt"
        )
    return PoseModel.load(ck, category=category)


def add_analysis_commands(sub) -> None:
    """``nvsm analyse matching|pca``."""
    an = sub.add_parser("analyse", help="the paper's analyses").add_subparsers(dest="analyse_command", required=True)
    p = an.add_parser("matching", help="matching quality vs azimuth offset (paper section 4.3)")
    p.add_argument("--data", required=True)
    p.add_argument("--category", default="car")
    p.add_argument("--split", default="test")
    p.add_argument("--level", type=int, default=0, help="occlusion level of the pool")
    p.add_argument("--runs", nargs="*", default=[], help="trained runs whose features to compare with ImageNet's")
    p.add_argument("--anchors", type=int, default=20)
    p.add_argument("--top", type=int, default=3)
    p.add_argument(
        "--region",
        choices=REGIONS,
        default=NVSMConfig.region,
        help="cells averaged by the matching score (NVSMConfig.region)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="runs/analysis")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_analyse_matching)
    p = an.add_parser("pca", help="PCA of a run's features and mesh features (paper section 4.4)")
    p.add_argument("--run", required=True)
    p.add_argument("--data", required=True)
    p.add_argument("--split", default="test")
    p.add_argument("--n", type=int, default=3)
    p.add_argument("--out", default="runs/analysis/pca.png")
    p.set_defaults(func=cmd_analyse_pca)
