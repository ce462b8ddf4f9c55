"""The ``nvsm`` console script: one command with subcommands.

nvsm info                 versions, threads, and which rasteriser backends work here
nvsm smoke [--out DIR]    a small end-to-end run of what exists (render, agree, recover a pose)
nvsm data install         install the Debian 3D models and backgrounds (root, apt-get)
nvsm data synth           build the rendered benchmark
nvsm data sheet           contact sheets of the 3D models at azimuth 0/90/180/270
nvsm data card            a dataset's card: counts per category, split and occlusion level
nvsm data pascal3d        convert a PASCAL3D+ release into the nvsm format
nvsm data kitti           convert KITTI object data into the nvsm format
nvsm data photos          photos listed in an index (box, coarse viewpoint or nothing) into the nvsm format
nvsm data split           draw a few-shot labelled subset, reproducible from its seed (--out: a
                          protocol dataset: labelled train, unlabelled pool, held-out test)
nvsm train                train a pose model (--method nemo|nvsm) into a run folder (resumable)
nvsm eval                 evaluate a run on a dataset split (JSON + markdown)
nvsm predict              pose of objects in photos (a box each, or --detect), as JSON/CSV, drawn on the photos
nvsm serve                a local web page to try a run on photos (and its JSON endpoint)
nvsm demo [--quick]       NVSM vs NeMo from 7 labels on the rendered cars, with a report
nvsm analyse matching     matching quality vs azimuth offset (ImageNet vs trained features)
nvsm analyse pca          PCA of a run's features and mesh features
nvsm bench --config P     the paper's experiments: methods x categories x budgets x seeds
nvsm kitti-protocol       the paper's KITTI protocol: NeMo and NVSM from 7/20/50 real labelled cars

``python -m nvsm ...`` runs the same command line; ``torchrun --nproc-per-node N -m nvsm train
--method nemo|nvsm ...`` trains data-parallel over N processes (docs/distributed.md); every other command
runs in one process and is refused under torchrun.
"""

from __future__ import annotations

import argparse
import logging
import math
import platform
import sys
from pathlib import Path

import torch

from nvsm import dist
from nvsm.analysis import matching_quality, pca_figure, plot_matching
from nvsm.api import evaluate, load_run, train_run
from nvsm.app import ServeConfig, require_flask, serve
from nvsm.bench import EXECUTORS, BenchConfig, parse_devices, run_bench, write_tables
from nvsm.config import RunConfig, preset_path
from nvsm.data.assets import AssetError
from nvsm.data.car_models import parse_car_models
from nvsm.data.card import contact_sheet, dataset_card
from nvsm.data.format import Dataset, DatasetError
from nvsm.data.install import install_assets
from nvsm.data.kitti import convert_kitti
from nvsm.data.pascal3d import convert_pascal3d
from nvsm.data.photos import convert_photos, parse_aspect_for
from nvsm.data.protocol import protocol_dataset
from nvsm.data.splits import fewshot_split, save_split
from nvsm.data.synth import SynthConfig, build_synth, load_instances
from nvsm.demo import run_demo
from nvsm.demo_real import run_demo_real
from nvsm.detect import DetectConfig, Detector, check_detect_options
from nvsm.io import WriteError, check_writable, json_text, read_json, write_json, write_text
from nvsm.kitti_protocol import METHODS as PROTOCOL_METHODS
from nvsm.kitti_protocol import PROFILES as PROTOCOL_PROFILES
from nvsm.kitti_protocol import run_protocol
from nvsm.methods import trainable_methods
from nvsm.model import PoseModel
from nvsm.nvsm import NVSMConfig
from nvsm.predict import check_output, jobs_from_paths, predict_jobs, read_boxes, write_results
from nvsm.predict_detect import predict_detected
from nvsm.render import get_rasterizer, gl_available, gl_error
from nvsm.settings import add_arguments, given_options, merge, read_yaml
from nvsm.smoke import run_smoke, smoke_ok
from nvsm.train import TrainConfig, check_device, metrics_markdown, model_config_for
from nvsm.validate import number_arg
from nvsm.version import __version__

log = logging.getLogger("nvsm")


def _setup_logging(verbose: bool) -> None:
    """Log to stderr; under torchrun the ranks other than 0 log warnings and errors only, each
    line prefixed with its rank (rank 0 logs as one process does)."""
    r = dist.env_rank()
    if r == 0:
        level = logging.DEBUG if verbose else logging.INFO
        logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    else:
        logging.basicConfig(level=logging.WARNING, format=f"%(levelname)s [rank {r}] %(name)s: %(message)s")


DATA_PARALLEL_COMMANDS = ("train",)
"""The commands that run under torchrun (``WORLD_SIZE`` > 1); the others are refused there."""


def check_launch(command: str) -> None:
    """Refuse a command other than :data:`DATA_PARALLEL_COMMANDS` under torchrun.

    Raises:
        RuntimeError: ``WORLD_SIZE`` > 1 for such a command, naming it.
    """
    if command not in DATA_PARALLEL_COMMANDS:
        dist.require_one_process(f"nvsm {command}")


def cmd_info(args: argparse.Namespace) -> int:
    gl = gl_available()
    info = {
        "nvsm": __version__,
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "cuda_available": torch.cuda.is_available(),
        "gl_backend": gl,
        "gl_renderer": get_rasterizer("gl").renderer if gl else None,
        "gl_error": None if gl else gl_error(),
    }
    print(json_text(info, indent=2))
    return 0


def cmd_smoke(args: argparse.Namespace) -> int:
    report = run_smoke(args.out, steps=args.steps, seed=args.seed, skip_data=args.skip_data)
    print(json_text(report, indent=2))
    if not smoke_ok(report):
        log.error("smoke run failed its checks")
        return 1
    return 0


def cmd_data_install(args: argparse.Namespace) -> int:
    return install_assets(args.categories, wheels=args.wheels)


def cmd_data_synth(args: argparse.Namespace) -> int:
    cfg = SynthConfig(
        categories=tuple(args.categories),
        n_train=args.train,
        n_test=args.test,
        scale=args.scale,
        seed=args.seed,
        procedural=args.procedural,
        max_instances=args.max_instances,
        elevation_mean_deg=args.elevation[0],
        elevation_std_deg=args.elevation[1],
        elevation_range_deg=tuple(args.elevation_range),
        body_colour_jitter=args.colour_jitter,
        blur_max=args.blur,
        noise_max=args.noise,
        jpeg_quality_min=args.jpeg_quality,
        lamps=args.lamps,
        car_models=args.car_models,
        body_paint=args.body_paint,
        body_hsv_jitter=args.body_hsv_jitter,
        body_pattern=args.body_pattern,
        specular_max=args.specular,
        lighting=args.lighting,
        background_dir=args.background_dir,
        background_share=args.background_share,
        elevation_dist=args.elevation_dist,
        stretch_max=args.stretch,
    )
    if args.procedural:
        log.warning("PROCEDURAL FALLBACK: parametric vehicles; results on it are never the benchmark")
    out = build_synth(args.out, cfg, overwrite=args.overwrite, progress=not args.no_progress)
    _write_card(out)
    return 0


def cmd_data_sheet(args: argparse.Namespace) -> int:
    cfg = SynthConfig(
        scale=args.scale, procedural=args.procedural, max_instances=args.max_instances, car_models=args.car_models
    )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for cat in args.categories:
        meshes = load_instances(cat, cfg)
        h, w = cfg.crop(cat)
        pages = math.ceil(len(meshes) / args.per_page)
        for k in range(pages):
            page = meshes[k * args.per_page : (k + 1) * args.per_page]
            name = f"{cat}.png" if pages == 1 else f"{cat}_{k + 1:02d}.png"
            contact_sheet(page, (h, w), 3000.0 * args.scale).save(out / name)
            log.info("wrote %s (%d instances)", out / name, len(page))
    return 0


def cmd_data_card(args: argparse.Namespace) -> int:
    print(dataset_card(args.data))
    return 0


def cmd_data_pascal3d(args: argparse.Namespace) -> int:
    convert_pascal3d(
        args.root,
        args.out,
        categories=args.categories,
        scale=args.scale,
        on_error=args.on_error,
        overwrite=args.overwrite,
    )
    return 0


def cmd_data_kitti(args: argparse.Namespace) -> int:
    convert_kitti(
        args.root,
        args.out,
        scale=args.scale,
        min_box_side=args.min_box_side,
        max_truncation=args.max_truncation,
        metres_per_unit=args.metres_per_unit,
        on_error=args.on_error,
        overwrite=args.overwrite,
        seed=args.seed,
    )
    return 0


def _write_card(out: str | Path) -> None:
    """Write a converted dataset's ``CARD.md`` (:func:`nvsm.data.format.dataset_card`) and print it."""
    card = dataset_card(out)
    write_text(Path(out) / "CARD.md", card, "dataset card")
    print(card)


def cmd_data_photos(args: argparse.Namespace) -> int:
    try:
        out = convert_photos(
            args.index,
            args.root,
            args.out,
            category=args.category,
            scale=args.scale,
            fit=args.fit,
            fill=args.fill,
            aspect=args.aspect,
            aspect_for=parse_aspect_for(args.aspect_for),
            datasets=args.datasets,
            split_by=args.split_by,
            split_name=args.split_name,
            reference_elevation_deg=args.reference_elevation,
            on_error=args.on_error,
            overwrite=args.overwrite,
            progress=not args.no_progress,
        )
    except (DatasetError, FileExistsError, ValueError) as exc:
        log.error("%s", exc)
        return 2
    _write_card(out)
    return 0


def cmd_data_split(args: argparse.Namespace) -> int:
    if args.out is not None:  # a protocol dataset (nvsm.data.protocol)
        out = protocol_dataset(
            args.data,
            args.out,
            args.category,
            args.shots,
            args.seed,
            extra_labelled=args.extra_labelled,
            extra_unlabelled=args.extra_unlabelled,
            test_split=args.test_split,
            overwrite=args.overwrite,
            progress=not args.no_progress,
        )
        _write_card(out)
        return 0
    if args.extra_labelled or args.extra_unlabelled:
        log.error("--extra-labelled, --extra-unlabelled: only with --out (a protocol dataset)")
        return 2
    ds = Dataset(args.data)
    info = fewshot_split(ds.split(args.category, args.split), args.shots, args.seed)
    path = save_split(args.data, info)
    print(json_text({"file": str(path), **info}, indent=2))
    return 0


def _shots(text: str) -> int | None:
    """``--shots``: a whole number, or ``all`` (``None``: every labelled training image)."""
    if text == "all":
        return None
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number or 'all', got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1 (or 'all'), got {v}")
    return v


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
        drop = [k for k in (read, "pool" if args.method != "nvsm" else None) if read != args.method and k in raw]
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
    if raw.get("method", "nemo") != "nvsm":
        if "nvsm" in over:
            raise ValueError(f"--{next(iter(over['nvsm'])).replace('_', '-')}: an NVSM option; add --method nvsm")
        if "pool" in over:
            raise ValueError("--unlabelled: an unlabelled pool is for --method nvsm only")
    return RunConfig.from_dict(raw, args.config or args.preset or "nvsm train")


def cmd_train(args: argparse.Namespace) -> int:
    train_run(train_config_from_args(args), args.out, progress=not args.no_progress)  # = nvsm.fit without the load
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    if args.real and args.device != "cpu":
        log.error("--device: nvsm demo --real runs on the CPU; --device is for the rendered-car demo")
        return 2
    if args.real:
        out = args.out if args.out is not None else "runs/demo-real"
        cmd = "nvsm demo --real" + (" --quick" if args.quick else "")
        cmd += f" --real-pool {args.real_pool}" if args.real_pool else ""
        cmd += f" --data {args.data}" if args.data else ""
        cmd += f" --out {args.out}" if args.out is not None else ""
        report = run_demo_real(
            out=out,
            data=args.data,
            real_pool=args.real_pool,
            quick=args.quick,
            seed=args.seed,
            progress=not args.no_progress,
            command=cmd,
        )
        print(Path(report).read_text())
        print(f"report: {report}")
        return 0
    if args.real_pool is not None:
        log.error("--real-pool: for nvsm demo --real only")
        return 2
    check_device(args.device, "--device")
    report = run_demo(
        out=args.out or "runs/demo",
        data=args.data,
        quick=args.quick,
        shots=args.shots,
        seed=args.seed,
        progress=not args.no_progress,
        device=args.device,
    )
    print(Path(report).read_text())
    print(f"report: {report}")
    return 0


def cmd_analyse_matching(args: argparse.Namespace) -> int:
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
    model, _ = _load_run(args.run)
    split = Dataset(args.data).split(model.config.category, args.split)
    recs = [r for r in split.records if r.occlusion_level == 0][: args.n]
    path = pca_figure(model, split, recs, args.out)
    log.info("wrote %s", path)
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    cfg = BenchConfig.load(args.config)
    if args.out:
        cfg.out = args.out
    if args.parallel is not None:
        cfg.parallel = args.parallel
    if args.devices is not None:
        cfg.devices = parse_devices(args.devices)
    if args.executor is not None:
        cfg.executor = args.executor
    given = {k: getattr(args, f"slurm_{k}") for k in ("partition", "time", "gpus_per_node", "cpus_per_task", "mem_gb")}
    given["max_jobs"] = args.slurm_max_jobs
    given = {k: v for k, v in given.items() if v is not None}
    if given and cfg.executor == "pool":
        raise ValueError(
            f"--slurm-{next(iter(given)).replace('_', '-')}: SLURM settings are for --executor submitit "
            "(or local), but the executor is pool"
        )
    cfg.slurm = {**cfg.slurm, **given}
    if args.tables_only:
        res = read_json(cfg.out_dir / "results.json", "bench results")
        print(write_tables(res, cfg.out_dir, cfg).read_text())
        return 0
    path = run_bench(
        cfg,
        progress=not args.no_progress,
        max_hours=args.max_hours,
        rerun_stale=args.rerun_stale,
        rerun=tuple(args.rerun),
    )
    print((path.parent / "tables.md").read_text())
    log.info("wrote %s and %s", path, path.parent / "tables.md")
    return 0


def _load_run(run: str, category: str | None = None):
    path = Path(run)
    ck = path / "model.pt" if path.is_dir() else path
    if not ck.exists():
        raise ValueError(
            f"{run}: no model.pt (is the run finished? nvsm train writes it at the end)"
            if path.is_dir()
            else f"{run}: not found; give a run folder or its model.pt"
        )
    return PoseModel.load(ck, category=category)


def cmd_eval(args: argparse.Namespace) -> int:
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
        steps=args.steps,
        starts=args.starts,
        backend=args.backend,
        limit=args.limit,
        device=args.device,
        progress=not args.no_progress,
        amp=not args.no_amp,
        flip_test=args.flip_test,
        front_back=args.front_back,
        front_back_diagonal=args.front_back_diagonal,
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


EVAL_BYTES = 4 * 2**20
"""Free space ``nvsm eval`` asks for before it starts (its JSON and markdown are well below)."""


def cmd_predict(args: argparse.Namespace) -> int:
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


def cmd_serve(args: argparse.Namespace) -> int:
    opts = given_options(args)
    try:
        require_flask()
    except ImportError as exc:
        log.error("%s", exc)
        return 2
    run = load_run(args.run)
    detect = DetectConfig(**opts.get("detection", {}))
    serve(run, ServeConfig(**opts.get("server", {})), detect, strict=bool(opts.get("detection")))
    return 0


def _whole_number(text: str, low: int) -> int:
    """argparse type: a whole number >= ``low``."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if v < low:
        raise argparse.ArgumentTypeError(f"must be >= {low}, got {v}")
    return v


def _at_least_1(text: str) -> int:
    """argparse type: a whole number >= 1."""
    return _whole_number(text, 1)


def _at_least_0(text: str) -> int:
    """argparse type: a whole number >= 0."""
    return _whole_number(text, 0)


_count = number_arg(0, whole=True)  # image counts
_positive = number_arg(0, low_open=True)  # scales
_nonnegative = number_arg(0)
_finite = number_arg()


def _add_basic_commands(sub) -> None:
    """``nvsm info`` and ``nvsm smoke``."""
    p = sub.add_parser("info", help="versions and available backends")
    p.set_defaults(func=cmd_info)
    p = sub.add_parser("smoke", help="small end-to-end run of what exists")
    p.add_argument("--out", default="runs/smoke")
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--skip-data", action="store_true", help="skip the tiny rendered-data build")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_smoke)


def _car_models_arg(text: str) -> tuple[str, ...]:
    try:
        return parse_car_models(text)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def _add_car_models(p) -> None:
    p.add_argument(
        "--car-models",
        type=_car_models_arg,
        default=SynthConfig.car_models,
        metavar="SOURCES",
        help="cars: comma-separated model sources: torcs (default, the benchmark), metadrive, smarts, "
        "folder:PATH (a folder of Kenney Car Kit and OpenMATERIAL models), trigger-rally (unseen models: "
        "with --train 0); docs/data.md",
    )


def _add_data_commands(sub) -> None:
    """``nvsm data ...``: build, convert, inspect and split datasets."""
    data = sub.add_parser("data", help="datasets: build, convert, inspect, split").add_subparsers(
        dest="data_command", required=True
    )
    cats = ["car", "aeroplane", "boat"]
    p = data.add_parser("install", help="install the Debian 3D models and backgrounds (root)")
    p.add_argument("--categories", nargs="+", default=cats, choices=cats)
    p.add_argument("--wheels", default=None, help="folder holding the metadrive/smarts wheels (no network: no pip)")
    p.set_defaults(func=cmd_data_install)
    p = data.add_parser("synth", help="build the rendered benchmark")
    p.add_argument("--out", default="data/synth")
    p.add_argument("--categories", nargs="+", default=cats, choices=cats)
    p.add_argument("--train", type=_count, default=600, help="training images per category")
    p.add_argument("--test", type=_count, default=200, help="test images per category (each at every occlusion level)")
    p.add_argument("--scale", type=_positive, default=0.5, help="crop scale (1 = NeMo's crops, focal 3000)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-instances", type=_at_least_1, default=48)
    p.add_argument(
        "--procedural",
        action="store_true",
        help="parametric vehicles instead of the Debian models (fallback; never the benchmark)",
    )
    g = p.add_argument_group("realism", "options toward real photographs (defaults: the benchmark as it was)")
    g.add_argument(
        "--elevation",
        type=_finite,
        nargs=2,
        default=[12.0, 12.0],
        metavar=("MEAN", "STD"),
        help="camera elevation prior, normal(MEAN, STD) degrees (street photos: e.g. 7 5)",
    )
    g.add_argument(
        "--elevation-range",
        type=_finite,
        nargs=2,
        default=[-15.0, 60.0],
        metavar=("LO", "HI"),
        help="elevations are clipped to this range, degrees (street photos: e.g. 0 15)",
    )
    g.add_argument(
        "--colour-jitter", type=_nonnegative, default=0.0, help="body hue/saturation randomisation, 0-0.5 (0: off)"
    )
    g.add_argument("--blur", type=_nonnegative, default=0.0, help="Gaussian blur sigma up to this many pixels (0: off)")
    g.add_argument("--noise", type=_nonnegative, default=0.0, help="sensor noise std up to this, 0-255 units (0: off)")
    g.add_argument("--jpeg-quality", type=int, default=None, help="re-encode as JPEG at quality between this and 95")
    g.add_argument("--lamps", action="store_true", help="cars: red tail lamps and pale head lamps on every model")
    _add_car_models(p)
    g.add_argument("--body-paint", type=float, default=0.0, help="share of images repainted in a real car colour")
    g.add_argument("--body-hsv-jitter", type=float, default=0.0, help="else the livery's hue/sat/value jitter, 0-1")
    g.add_argument("--body-pattern", type=float, default=0.0, help="share of images with a random body pattern")
    g.add_argument("--specular", type=float, default=0.0, help="metallic-like highlight strength up to this (0: off)")
    g.add_argument("--lighting", choices=("default", "wide"), default="default", help="light direction/strength range")
    g.add_argument("--background-dir", default=None, help="street photos (or KITTI image_2 + label_2) as backgrounds")
    g.add_argument("--background-share", type=float, default=1.0, help="share of images on --background-dir photos")
    g.add_argument("--elevation-dist", choices=("normal", "street"), default="normal", help="street: 80%% in 0-20 deg")
    g.add_argument("--stretch", type=float, default=0.0, help="per-axis model stretch U(1-s, 1+s) (e.g. 0.1)")
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_data_synth)
    p = data.add_parser("sheet", help="contact sheets of the 3D models")
    p.add_argument("--out", default="data/sheets")
    p.add_argument("--categories", nargs="+", default=cats, choices=cats)
    p.add_argument("--scale", type=float, default=0.5)
    p.add_argument("--per-page", type=int, default=12)
    p.add_argument("--max-instances", type=int, default=48)
    p.add_argument("--procedural", action="store_true")
    _add_car_models(p)
    p.set_defaults(func=cmd_data_sheet)
    p = data.add_parser("card", help="a dataset's card (markdown)")
    p.add_argument("--data", required=True)
    p.set_defaults(func=cmd_data_card)
    for name, fn, help_ in (
        ("pascal3d", cmd_data_pascal3d, "convert PASCAL3D+ release1.1"),
        ("kitti", cmd_data_kitti, "convert KITTI object data"),
    ):
        p = data.add_parser(name, help=help_)
        p.add_argument("--root", required=True)
        p.add_argument("--out", required=True)
        p.add_argument("--scale", type=_positive, default=1.0)
        p.add_argument("--on-error", choices=["stop", "skip"], default="stop")
        p.add_argument("--overwrite", action="store_true")
        if name == "pascal3d":
            p.add_argument("--categories", nargs="+", default=None)
        else:
            p.add_argument("--min-box-side", type=float, default=100)
            p.add_argument("--max-truncation", type=float, default=0.2)
            p.add_argument("--metres-per-unit", type=float, default=4.0)
            p.add_argument("--seed", type=int, default=0)
        p.set_defaults(func=fn)
    p = data.add_parser("photos", help="photos listed in an index.jsonl (file, bbox, viewpoint) into the nvsm format")
    p.add_argument("--index", required=True, help="JSON lines: file, optional bbox, viewpoint, dataset, width, height")
    p.add_argument("--root", required=True, help="folder the index's file paths are relative to")
    p.add_argument("--out", required=True)
    p.add_argument("--category", default="car")
    p.add_argument(
        "--scale",
        type=_positive,
        default=0.5,
        help="crop scale; must match the models' data (nvsm data synth's default 0.5: car 128x336)",
    )
    p.add_argument(
        "--fit",
        choices=["object", "crop"],
        default="object",
        help="object: the box as the category's cuboid at distance 5; crop: the box fitted into the crop",
    )
    p.add_argument(
        "--reference-elevation",
        type=float,
        default=0.0,
        help="camera elevation (degrees) of the cuboid box that --fit object matches boxes to",
    )
    p.add_argument(
        "--fill", type=float, default=1.0, help="the object covers this share of its box (<1: boxes with a margin)"
    )
    p.add_argument(
        "--aspect", type=float, default=1.0, help="stretch photos horizontally by this factor first (undo a squash)"
    )
    p.add_argument("--aspect-for", nargs="+", default=[], metavar="DATASET=FACTOR", help="--aspect per index dataset")
    p.add_argument("--datasets", nargs="+", default=None, help="keep only photos of these index datasets")
    p.add_argument(
        "--split-by",
        choices=["label", "dataset"],
        default="label",
        help="label: unlabelled photos -> train, viewpoint/pose -> test; dataset: one split per index dataset",
    )
    p.add_argument("--split-name", default=None, help="put every photo into this one split")
    p.add_argument("--on-error", choices=["stop", "skip"], default="stop")
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_data_photos)
    p = data.add_parser("split", help="few-shot labelled subset (7: spread over pose space; more: random)")
    p.add_argument("--data", required=True)
    p.add_argument("--category", required=True)
    p.add_argument("--split", default="train")
    p.add_argument("--shots", type=int, required=True)
    p.add_argument("--seed", type=int, default=0)
    g = p.add_argument_group("protocol dataset", "with --out: labelled train, unlabelled pool, held-out test")
    g.add_argument("--out", default=None, help="write a protocol dataset here (nvsm.data.protocol)")
    g.add_argument(
        "--extra-labelled",
        nargs="+",
        default=[],
        metavar="DATA",
        help="datasets whose <category>/train labels all join the labelled split (same crop scale)",
    )
    g.add_argument(
        "--extra-unlabelled",
        nargs="+",
        default=[],
        metavar="DATA[:SPLIT]",
        help="datasets whose split (default train) joins the unlabelled pool, labels dropped (same crop scale)",
    )
    g.add_argument("--test-split", default="test", help="the held-out split of --data")
    g.add_argument("--overwrite", action="store_true")
    g.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_data_split)


def _add_training_commands(sub) -> None:
    """``nvsm train``, ``nvsm eval`` and ``nvsm demo``."""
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
    g = p.add_argument_group("pool", "NVSM's unlabelled pool (--method nvsm)")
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
    p = sub.add_parser("eval", help="evaluate a run")
    p.add_argument("--run", required=True)
    p.add_argument("--data", required=True)
    p.add_argument("--split", default="test")
    p.add_argument(
        "--schedule",
        choices=["default", "nemo"],
        default="default",
        help="default: 144 initial poses + 30 steps; nemo: 300 steps",
    )
    p.add_argument(
        "--steps",
        type=_at_least_0,
        default=None,
        help="refinement steps of the default schedule (default: 30; 0: the best initial pose)",
    )
    p.add_argument("--starts", type=_at_least_1, default=None, help="grid poses refined per image (default 1, as NeMo)")
    p.add_argument(
        "--flip-test",
        action="store_true",
        help="score the initial grid on each crop and on its mirror at the mirrored poses (PoseConfig.flip_test)",
    )
    _add_front_back_flags(p)
    p.add_argument("--backend", default="auto")
    p.add_argument("--limit", type=_at_least_1, default=None, help="evaluate only the first N images")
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
    p = sub.add_parser("demo", help="NVSM vs NeMo from 7 labels on the rendered cars, with a report")
    p.add_argument("--out", default=None, help="output folder (default runs/demo, or runs/demo-real with --real)")
    p.add_argument(
        "--real",
        action="store_true",
        help="the real-photo demo: models from rendered labels (and real unlabelled photos) on real photos",
    )
    p.add_argument(
        "--real-pool",
        default=None,
        metavar="DIR",
        help="with --real: photos with an index.jsonl or a converted dataset (default: "
        "$NVSM_SHARED/data/real_car_photos; with neither, the command stops and says so)",
    )
    p.add_argument(
        "--data", default=None, help="dataset (default: data/synth, or data/synth-quick with --quick; built if missing)"
    )
    p.add_argument("--quick", action="store_true", help="a smoke run of a few minutes (small data, short training)")
    p.add_argument("--shots", type=int, default=7)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--device",
        default="cpu",
        help="where the models train and are evaluated (cpu, cuda, ...; not with --real, which runs on the CPU)",
    )
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_demo)


def _add_analysis_commands(sub) -> None:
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
    p.add_argument("--region", choices=["object", "full"], default="object")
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


def _add_bench_command(sub) -> None:
    """``nvsm bench``."""
    p = sub.add_parser("bench", help="the paper's experiments as one command (results.json, tables, plots)")
    p.add_argument(
        "--config", required=True, help="a shipped profile (small, default, paper-pascal3d, paper-kitti) or a YAML file"
    )
    p.add_argument("--out", default=None, help="output folder (default runs/bench/<name>)")
    p.add_argument("--tables-only", action="store_true", help="rewrite tables and plots from results.json")
    p.add_argument(
        "--max-hours",
        type=float,
        default=None,
        help="start no run after this many hours (re-run to continue; tables mark partial results)",
    )
    p.add_argument(
        "--rerun-stale",
        action="store_true",
        help="re-run finished runs whose settings changed (the old ones are kept as superseded)",
    )
    p.add_argument(
        "--rerun",
        nargs="+",
        default=[],
        metavar="KEY",
        help="re-run these finished runs (e.g. gene/all/shots7_seed0; the old ones are kept as superseded)",
    )
    p.add_argument(
        "--parallel",
        type=int,
        default=None,
        help="runs at once, each in its own process with its share of the threads; with --devices, runs per GPU "
        "(default: the profile's)",
    )
    p.add_argument(
        "--devices",
        default=None,
        metavar="0,1,...",
        help="GPUs to spread the runs over, one run per GPU at a time, each worker seeing only its own GPU "
        "(default: every visible GPU when the profile's device is cuda)",
    )
    p.add_argument(
        "--executor",
        choices=EXECUTORS,
        default=None,
        help="pool: processes of this machine; submitit: one SLURM job per run (pip install 'nvsm[cluster]'); "
        "local: submitit's local executor (default: the profile's, else pool)",
    )
    g = p.add_argument_group("SLURM", "job settings for --executor submitit (override the profile's slurm section)")
    g.add_argument("--slurm-partition", default=None)
    g.add_argument("--slurm-time", type=int, default=None, metavar="MIN", help="minutes a job may run")
    g.add_argument("--slurm-gpus-per-node", type=int, default=None, help="default 1 for a cuda profile, else 0")
    g.add_argument("--slurm-cpus-per-task", type=int, default=None, help="also each job's torch threads")
    g.add_argument("--slurm-mem-gb", type=float, default=None)
    g.add_argument("--slurm-max-jobs", type=int, default=None, help="jobs queued at once (default: every run)")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_bench)


def _add_front_back_flags(p: argparse.ArgumentParser) -> None:
    """``--front-back`` and ``--front-back-diagonal`` (:attr:`nvsm.pose.PoseConfig.frontback`)."""
    p.add_argument(
        "--front-back",
        action="store_true",
        help="after render-and-compare, refine each pose's twin turned 180 degrees in azimuth and keep the "
        "lower loss (PoseConfig.frontback, nvsm.frontback)",
    )
    p.add_argument(
        "--front-back-diagonal",
        action="store_true",
        help="--front-back with the front/back and left/right mirrored poses as candidates too",
    )


def _add_predict_command(sub) -> None:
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
    _add_front_back_flags(p)
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--detect", action="store_true", help="find the objects with a detector (one record per object)")
    add_arguments(p, DetectConfig, {"detection": "--detect's detector (nvsm.detect.DetectConfig)"})
    p.set_defaults(func=cmd_predict)


def _add_serve_command(sub) -> None:
    """``nvsm serve``."""
    p = sub.add_parser(
        "serve",
        help="a local web page to try a run on photos",
        description="Serve a page where a photo dropped in gets each object found (or a box drawn by hand), its "
        "cuboid drawn on the photo, azimuth, elevation, in-plane rotation, distance and confidence; and the same "
        "as JSON (POST /predict). Listens on 127.0.0.1 (this machine only) unless --host says otherwise. "
        "Needs Flask (pip install 'nvsm[app]').",
    )
    p.add_argument("--run", required=True, help="a NeMo, NVSM or anchors run folder, or its model.pt")
    add_arguments(p, ServeConfig, {"server": "where it listens, what it accepts (nvsm.app.ServeConfig)"})
    add_arguments(p, DetectConfig, {"detection": "the detector used when no box is drawn (nvsm.detect.DetectConfig)"})
    p.set_defaults(func=cmd_serve)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="nvsm", description="Neural View Synthesis and Matching (NeurIPS 2021)")
    ap.add_argument("-v", "--verbose", action="store_true")
    sub = ap.add_subparsers(dest="command", required=True)
    _add_basic_commands(sub)
    _add_data_commands(sub)
    _add_training_commands(sub)
    _add_analysis_commands(sub)
    _add_bench_command(sub)
    _add_predict_command(sub)
    _add_serve_command(sub)
    _add_protocol_command(sub)
    return ap


def cmd_kitti_protocol(args: argparse.Namespace) -> int:
    report = run_protocol(
        args.data,
        args.out,
        shots=tuple(args.shots),
        methods=tuple(args.methods),
        extra_labelled=args.extra_labelled,
        extra_unlabelled=args.extra_unlabelled,
        seed=args.seed,
        profile=args.profile,
        progress=not args.no_progress,
        command="nvsm kitti-protocol " + " ".join(sys.argv[2:]),
    )
    print(Path(report).read_text())
    return 0


def _add_protocol_command(sub) -> None:
    """``nvsm kitti-protocol``: the paper's KITTI few-shot protocol (nvsm.kitti_protocol)."""
    p = sub.add_parser("kitti-protocol", help="NeMo and NVSM from 7/20/50 labelled real cars, on held-out cars")
    p.add_argument("--data", required=True, help="converted KITTI cars (nvsm data kitti): car/train and car/test")
    p.add_argument("--out", default="runs/kitti-protocol")
    p.add_argument("--shots", type=int, nargs="+", default=[7, 20, 50])
    p.add_argument("--methods", nargs="+", default=list(PROTOCOL_METHODS), choices=PROTOCOL_METHODS)
    p.add_argument("--extra-labelled", nargs="+", default=[], metavar="DATA", help="e.g. rendered labels (same scale)")
    p.add_argument("--extra-unlabelled", nargs="+", default=[], metavar="DATA[:SPLIT]", help="more pool images")
    p.add_argument("--profile", choices=sorted(PROTOCOL_PROFILES), default="default")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_kitti_protocol)


EXIT_ERROR = 2
"""Exit status of a command refused or stopped by bad input (as argparse's for bad options)."""


def _user_error_types() -> tuple[type[BaseException], ...]:
    """The errors that a command reports as one line (bad input, files, the machine), not as a crash.

    The project's own classes (:class:`nvsm.data.format.DatasetError`, :class:`nvsm.io.CheckpointError`,
    :class:`nvsm.io.FolderInUseError`) are ``ValueError``; :class:`nvsm.io.WriteError` is an ``OSError``.
    """

    return (ValueError, OSError, RuntimeError, AssetError)


def report_error(exc: BaseException, verbose: bool) -> int:
    """Log ``exc`` as one line (with its traceback only when ``verbose``); return :data:`EXIT_ERROR`."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    if isinstance(exc, RuntimeError) and not verbose:
        text += " (nvsm -v ... shows where)"
    if verbose:
        log.error("%s", text, exc_info=exc)
    else:
        log.error("%s", text)
    return EXIT_ERROR


def main(argv: list[str] | None = None) -> int:
    """Run one command; bad input of any kind ends it with one line naming the file or argument and
    exit status 2 (:func:`report_error`), a traceback only with ``-v``."""
    args = build_parser().parse_args(argv)
    _setup_logging(args.verbose)
    try:
        check_launch(args.command)
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        log.error("interrupted")
        return 130
    except _user_error_types() as exc:
        return report_error(exc, args.verbose)
    finally:
        dist.shutdown()  # the process group of a torchrun launch, if one started


if __name__ == "__main__":
    sys.exit(main())
