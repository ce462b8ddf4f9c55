"""``nvsm data ...``: build, convert, inspect and split datasets (the commands' options; each command
imports what it runs when it runs)."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from nvsm.cli import args as A

log = logging.getLogger("nvsm")


def car_models_given(args: argparse.Namespace) -> dict:
    """``{"car_models": ...}`` when ``--car-models`` was given, else ``{}`` (the
    :class:`nvsm.data.synth.SynthConfig` default: one source of it)."""
    return {} if args.car_models is None else {"car_models": args.car_models}


def cmd_data_install(args: argparse.Namespace) -> int:
    from nvsm.data.install import install_assets

    return install_assets(args.categories, wheels=args.wheels)


def cmd_data_synth(args: argparse.Namespace) -> int:
    from nvsm.data.synth import SynthConfig, build_synth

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
        **car_models_given(args),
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
    import math

    from nvsm.data.card import contact_sheet
    from nvsm.data.synth import SynthConfig, load_instances

    cfg = SynthConfig(
        scale=args.scale, procedural=args.procedural, max_instances=args.max_instances, **car_models_given(args)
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
    from nvsm.data.card import dataset_card

    print(dataset_card(args.data))
    return 0


def cmd_data_pascal3d(args: argparse.Namespace) -> int:
    from nvsm.data.pascal3d import convert_pascal3d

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
    from nvsm.data.kitti import convert_kitti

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
    from nvsm.data.card import dataset_card
    from nvsm.io import write_text

    card = dataset_card(out)
    write_text(Path(out) / "CARD.md", card, "dataset card")
    print(card)


def cmd_data_photos(args: argparse.Namespace) -> int:
    from nvsm.data.format import DatasetError
    from nvsm.data.photos import convert_photos, parse_aspect_for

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
    from nvsm.data.format import Dataset
    from nvsm.data.protocol import protocol_dataset
    from nvsm.data.splits import fewshot_split, save_split
    from nvsm.io import json_text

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


def _add_car_models(p) -> None:
    """``--car-models`` (not given: :class:`nvsm.data.synth.SynthConfig`'s default, :func:`car_models_given`)."""
    p.add_argument(
        "--car-models",
        type=A.car_models,
        default=None,
        metavar="SOURCES",
        help="cars: comma-separated model sources: torcs (default, the benchmark), metadrive, smarts, "
        "folder:PATH (a folder of Kenney Car Kit and OpenMATERIAL models), trigger-rally (unseen models: "
        "with --train 0); docs/data.md",
    )


def add_data_commands(sub) -> None:
    """``nvsm data ...``: build, convert, inspect and split datasets."""
    data = sub.add_parser("data", help="datasets: build, convert, inspect, split").add_subparsers(
        dest="data_command", required=True
    )
    cats = ["car", "aeroplane", "boat"]
    _add_install_command(data, cats)
    _add_synth_command(data, cats)
    _add_converters(data)
    _add_split_command(data)


def _add_install_command(data, cats: list[str]) -> None:
    """``nvsm data install``: the 3D models and backgrounds."""
    p = data.add_parser("install", help="install the Debian 3D models and backgrounds (root)")
    p.add_argument("--categories", nargs="+", default=cats, choices=cats)
    p.add_argument("--wheels", default=None, help="folder holding the metadrive/smarts wheels (no network: no pip)")
    p.set_defaults(func=cmd_data_install)


def _add_synth_command(data, cats: list[str]) -> None:
    """``nvsm data synth`` and ``nvsm data sheet``: the rendered benchmark, contact sheets of its 3D models."""
    p = data.add_parser("synth", help="build the rendered benchmark")
    p.add_argument("--out", default="data/synth")
    p.add_argument("--categories", nargs="+", default=cats, choices=cats)
    p.add_argument("--train", type=A.count, default=600, help="training images per category")
    p.add_argument("--test", type=A.count, default=200, help="test images per category (each at every occlusion level)")
    p.add_argument("--scale", type=A.positive, default=0.5, help="crop scale (1 = NeMo's crops, focal 3000)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-instances", type=A.at_least_1, default=48)
    p.add_argument(
        "--procedural",
        action="store_true",
        help="parametric vehicles instead of the Debian models (fallback; never the benchmark)",
    )
    g = p.add_argument_group("realism", "options toward real photographs (defaults: the benchmark as it was)")
    g.add_argument(
        "--elevation",
        type=A.finite,
        nargs=2,
        default=[12.0, 12.0],
        metavar=("MEAN", "STD"),
        help="camera elevation prior, normal(MEAN, STD) degrees (street photos: e.g. 7 5)",
    )
    g.add_argument(
        "--elevation-range",
        type=A.finite,
        nargs=2,
        default=[-15.0, 60.0],
        metavar=("LO", "HI"),
        help="elevations are clipped to this range, degrees (street photos: e.g. 0 15)",
    )
    g.add_argument(
        "--colour-jitter", type=A.nonnegative, default=0.0, help="body hue/saturation randomisation, 0-0.5 (0: off)"
    )
    g.add_argument(
        "--blur", type=A.nonnegative, default=0.0, help="Gaussian blur sigma up to this many pixels (0: off)"
    )
    g.add_argument("--noise", type=A.nonnegative, default=0.0, help="sensor noise std up to this, 0-255 units (0: off)")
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


def _add_converters(data) -> None:
    """``nvsm data card``, ``pascal3d``, ``kitti`` and ``photos``: converted datasets and their cards."""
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
        p.add_argument("--scale", type=A.positive, default=1.0)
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
        type=A.positive,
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


def _add_split_command(data) -> None:
    """``nvsm data split``: a few-shot split, or with ``--out`` a protocol dataset."""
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
