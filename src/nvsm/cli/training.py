"""``nvsm train``, ``nvsm eval`` and ``nvsm predict``: a run trained, evaluated, and used on photos
(the commands' options; each command imports what it runs when it runs).

The render-and-compare options of ``eval`` and ``predict`` are generated from
:class:`nvsm.configs.pose.PoseConfig`'s settings (:func:`nvsm.settings.add_override_arguments`):
their help texts and defaults are the class's.
"""

from __future__ import annotations

import argparse
import logging
import math
from pathlib import Path

from nvsm.cli import args as A
from nvsm.config import RunConfig, preset_path
from nvsm.configs.detect import DetectConfig
from nvsm.configs.nvsm import NVSMConfig
from nvsm.configs.pose import PoseConfig
from nvsm.configs.train import TrainConfig
from nvsm.methods import get_method, pool_methods, trainable_methods
from nvsm.settings import add_arguments, add_override_arguments, given_options, merge, read_yaml

log = logging.getLogger("nvsm")

EVAL_POSE_SETTINGS = ("steps", "starts", "flip_test", "frontback", "frontback_diagonal", "backend")
"""The :class:`~nvsm.configs.pose.PoseConfig` settings ``nvsm eval`` has an option for (in this order)."""

PREDICT_POSE_SETTINGS = ("frontback", "frontback_diagonal")
"""The :class:`~nvsm.configs.pose.PoseConfig` settings ``nvsm predict`` has an option for."""

EVAL_BYTES = 4 * 2**20
"""Free space ``nvsm eval`` asks for before it starts (its JSON and markdown are well below)."""


def train_config_from_args(args: argparse.Namespace) -> RunConfig:
    """The run configuration of ``nvsm train``: library defaults < ``--preset`` < ``--config`` <
    the options given.

    Raises:
        ValueError: an unreadable file, an unknown section or setting, a wrong value (naming it).
    """
    raw: dict = {}
    if args.preset:
        raw = merge(raw, read_yaml(preset_path(args.preset)))
    if args.config:
        raw = merge(raw, read_yaml(args.config))
    over = given_options(args)
    if hasattr(args, "method"):
        over["method"] = args.method
        read = raw.get("method", "nemo")
        # --method over a file of another method: not that method's settings (nor NVSM's pool)
        pool = None if get_method(args.method).takes_pool else "pool"
        drop = [k for k in (read, pool) if read != args.method and k in raw]
        if drop:
            log.warning(
                "--method %s: leaving out the %s section(s) of %s (method %s's settings)",
                args.method,
                ", ".join(map(repr, drop)),
                args.config or args.preset,
                read,
            )
            raw = {k: v for k, v in raw.items() if k not in drop}
    raw = merge(raw, over)
    method = raw.get("method", "nemo")
    if method != "nvsm" and "nvsm" in over:
        raise ValueError(f"--{next(iter(over['nvsm'])).replace('_', '-')}: an NVSM option; add --method nvsm")
    if "pool" in over and not get_method(method).takes_pool:
        raise ValueError(
            f"--unlabelled: method {method} takes no unlabelled pool (the methods that do: {pool_methods()})"
        )
    return RunConfig.from_dict(raw, args.config or args.preset or "nvsm train")


def cmd_train(args: argparse.Namespace) -> int:
    from nvsm.api import train_run

    train_run(train_config_from_args(args), args.out, progress=not args.no_progress)  # = nvsm.fit without the load
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    from nvsm.api import evaluate, load_run
    from nvsm.data.format import Dataset
    from nvsm.io import WriteError, check_writable, json_text, write_text
    from nvsm.train import check_device, metrics_markdown

    check_device(args.device, "--device")
    out = Path(args.out) if args.out else (Path(args.run) if Path(args.run).is_dir() else Path(args.run).parent)
    run = load_run(args.run)
    ds = Dataset(args.data)
    ds.split(run.category, args.split)  # a missing split is refused before anything is written
    check_writable(out, "--out" if args.out else "the run folder (choose another with --out)", EVAL_BYTES)
    res = evaluate(
        run,
        ds,
        args.split,
        schedule=args.schedule,
        limit=args.limit,
        device=args.device,
        progress=not args.no_progress,
        amp=not args.no_amp,
        flip_test=args.flip_test,
        front_back=args.front_back,
        front_back_diagonal=args.front_back_diagonal,
        **{
            k: v
            for k, v in (("steps", args.steps), ("starts", args.starts), ("backend", args.backend))
            if v is not None
        },
    )
    res.update({"run": str(args.run), "data": str(args.data)})
    stem = f"eval_{Path(args.data).name}_{args.split}_{args.schedule}"  # a partial or shorter one keeps the full one
    stem += "".join(
        f"_{k}{v}" for k, v in (("steps", args.steps), ("starts", args.starts), ("limit", args.limit)) if v is not None
    )
    stem += "_flip" if args.flip_test else ""
    stem += "_fbd" if args.front_back_diagonal else "_fb" if args.front_back else ""
    md = metrics_markdown(
        res, f"{res['method']} on {args.data} {res['category']}/{args.split} ({args.schedule} schedule)"
    )
    try:
        write_text(out / f"{stem}.json", json_text(res, indent=2) + "\n", "evaluation")
        write_text(out / f"{stem}.md", md, "evaluation")
    except WriteError:
        print(json_text(res, indent=2))  # the computed result is kept: on stdout
        raise
    print(md)
    log.info("wrote %s.json and .md in %s", stem, out)
    return 0


def cmd_predict(args: argparse.Namespace) -> int:
    from nvsm.api import load_run
    from nvsm.detect import Detector, check_detect_options
    from nvsm.io import json_text
    from nvsm.predict import check_output, jobs_from_paths, predict_jobs, read_boxes, write_results
    from nvsm.predict_detect import predict_detected
    from nvsm.train import check_device

    try:
        if args.boxes and args.images:
            raise ValueError("give images or --boxes FILE.jsonl, not both")
        if args.boxes and args.box:
            raise ValueError("--box and --boxes: give one (a boxes file names each image's boxes)")
        if not args.boxes and not args.images:
            raise ValueError("no images: give IMAGE or FOLDER arguments, or --boxes FILE.jsonl")
        detection = check_detect_options(args)
        if args.focal is not None and not (math.isfinite(args.focal) and args.focal > 0):
            raise ValueError(f"--focal: must be a positive number of pixels, got {args.focal}")
        out = check_output(args.out)
        check_device(args.device, "--device")
        jobs = read_boxes(args.boxes, args.focal) if args.boxes else jobs_from_paths(args.images, args.box, args.focal)
        run = load_run(args.run)
        detector = None if detection is None else Detector(detection, run.category).load()
    except ValueError as exc:
        log.error("%s", exc)
        return 2
    run.pose_config.frontback = bool(args.front_back or args.front_back_diagonal)
    run.pose_config.frontback_diagonal = bool(args.front_back_diagonal)
    if detector is not None:
        records = predict_detected(run, detector, jobs, device=args.device, viz=args.viz, progress=not args.no_progress)
    else:
        records = predict_jobs(run, jobs, device=args.device, viz=args.viz, progress=not args.no_progress)
    print(json_text(records, indent=2))  # first: a failed --out write keeps them
    if out is not None:
        write_results(records, out)
        log.info("wrote %d records to %s", len(records), out)
    bad = sum("error" in r for r in records)
    if bad:
        log.error("%d of %d predictions failed (see their error entries)", bad, len(records))
    return 1 if bad else 0


def add_train_command(sub) -> None:
    """``nvsm train``: options from :class:`~nvsm.configs.train.TrainConfig` and
    :class:`~nvsm.configs.nvsm.NVSMConfig` (:func:`nvsm.settings.add_arguments`)."""
    p = sub.add_parser(
        "train",
        help="train a pose model",
        description="Train one run. Settings come from the library defaults, then --preset, then "
        "--config, then the options given here (each overriding the one before).",
    )
    p.add_argument(
        "--method",
        default=argparse.SUPPRESS,
        choices=trainable_methods(),
        help="the method that trains (default: the --config file's, else nemo)",
    )
    p.add_argument(
        "--config",
        default=None,
        metavar="FILE.yaml",
        help="a run file: method, data/model/loss/optimisation sections and the method's section "
        "(nvsm.config.RunConfig; a run folder's config.yaml is one)",
    )
    p.add_argument(
        "--preset",
        default=None,
        metavar="NAME",
        help="a shipped preset (recommended: the settings behind the benchmark's best numbers) or a YAML file, "
        "read before --config",
    )
    p.add_argument("--out", required=True, help="the run folder (resumed if it holds a checkpoint)")
    p.add_argument("--no-progress", action="store_true")
    add_arguments(p, TrainConfig)
    add_arguments(p, NVSMConfig, {"nvsm": "NVSM's EM training (--method nvsm; nvsm.nvsm.NVSMConfig)"})
    g = p.add_argument_group("pool", "the unlabelled pool of a method that takes one (nvsm.methods.pool_methods)")
    g.add_argument(
        "--unlabelled",
        dest="cfg:pool:unlabelled",
        default=argparse.SUPPRESS,
        metavar="DATA",
        help="the unlabelled pool from this dataset (e.g. photos from nvsm data photos) instead of the rest "
        "of --data's training split; its crops must match --data's",
    )
    g.add_argument(
        "--unlabelled-split",
        dest="cfg:pool:unlabelled_split",
        default=argparse.SUPPRESS,
        metavar="SPLIT",
        help="the split of --unlabelled that is the pool (default: train)",
    )
    p.set_defaults(func=cmd_train)


def add_eval_command(sub) -> None:
    """``nvsm eval``: the render-and-compare options are :class:`~nvsm.configs.pose.PoseConfig`'s."""
    default = PoseConfig()
    grid = default.azimuths * len(default.elevations_deg) * len(default.thetas_deg)
    p = sub.add_parser("eval", help="evaluate a run")
    p.add_argument("--run", required=True)
    p.add_argument("--data", required=True)
    p.add_argument("--split", default="test")
    p.add_argument(
        "--schedule",
        choices=["default", "nemo"],
        default="default",
        help=f"default: {grid} initial poses + {default.steps} steps; nemo: {PoseConfig.nemo().steps} steps",
    )
    add_override_arguments(p, PoseConfig, EVAL_POSE_SETTINGS)
    p.add_argument("--limit", type=A.at_least_1, default=None, help="evaluate only the first N images")
    p.add_argument(
        "--device", default="cpu", help="where the backbone and the pose estimation run (cpu, cuda, cuda:1, ...)"
    )
    p.add_argument(
        "--no-amp", action="store_true", help="on CUDA: the backbone in float32 too (default: float16 autocast)"
    )
    p.add_argument(
        "--out",
        default=None,
        metavar="DIR",
        help="folder for eval_<data>_<split>_<schedule>[_steps<N>][_starts<N>][_limit<N>][_flip].json and .md "
        "(default: the run folder)",
    )
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_eval)


def add_predict_command(sub) -> None:
    """``nvsm predict``."""
    p = sub.add_parser(
        "predict",
        help="pose of the object in photos (a box each, the whole image, or each object found with --detect)",
        description="Crop each photo around its box (the whole image without one; each object a COCO detector "
        "finds with --detect) as the converters do, estimate "
        "the pose and print one JSON record per box: the viewpoint relative to the ray through the box "
        "centre (degrees), the 3x3 rotation in the photo's camera frame, distance, confidence, or an "
        "error. Exit 1 if any failed.",
    )
    p.add_argument("--run", required=True, help="a NeMo, NVSM or anchors run folder, or its model.pt")
    p.add_argument(
        "images", nargs="*", metavar="IMAGE|FOLDER", help="image files, or folders (their images, sorted by name)"
    )
    p.add_argument(
        "--box",
        type=float,
        nargs=4,
        default=None,
        metavar=("X0", "Y0", "X1", "Y1"),
        help="the object's box in image pixels (every image)",
    )
    p.add_argument(
        "--boxes",
        default=None,
        metavar="FILE.jsonl",
        help='JSON lines {"image": PATH, "box": [x0, y0, x1, y1], "focal": PX (optional)}; several per '
        "image allowed; paths relative to the file",
    )
    p.add_argument(
        "--focal",
        type=float,
        default=None,
        metavar="PX",
        help="focal length in pixels (default: a 55-degree field of view across the longer side)",
    )
    p.add_argument(
        "--viz",
        default=None,
        metavar="DIR",
        help="draw each fitted cuboid and its box over the original photo into DIR/<stem>_pose.png",
    )
    p.add_argument("--out", default=None, metavar="FILE.jsonl|.csv", help="also write the records here")
    p.add_argument("--device", default="cpu", help="where the backbone and the pose fitting run (cpu, cuda, ...)")
    add_override_arguments(p, PoseConfig, PREDICT_POSE_SETTINGS)
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--detect", action="store_true", help="find the objects with a detector (one record per object)")
    add_arguments(p, DetectConfig, {"detection": "--detect's detector (nvsm.detect.DetectConfig)"})
    p.set_defaults(func=cmd_predict)
