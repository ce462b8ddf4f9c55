"""``nvsm data ...``: build, convert, inspect and split datasets (the commands' options; each command
imports what it runs when it runs)."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from nvsm.cli import args as A
from nvsm.configs.synth import CATEGORIES, RENDERED_DATA, SynthConfig
from nvsm.settings import add_override_arguments, override_values

log = logging.getLogger("nvsm")

SYNTH_OPTIONS = ("categories", "n_train", "n_test", "scale", "seed", "max_instances", "procedural")
"""The :class:`~nvsm.configs.synth.SynthConfig` settings ``nvsm data synth`` has an option for (in this
order), besides its realism options (:data:`SYNTH_REALISM_OPTIONS`), ``--elevation MEAN STD`` (two
settings: ``elevation_mean_deg``, ``elevation_std_deg``) and ``--car-models`` (comma-separated)."""
SYNTH_REALISM_OPTIONS = (
    "elevation_range_deg",
    "body_colour_jitter",
    "blur_max",
    "noise_max",
    "jpeg_quality_min",
    "lamps",
    "body_paint",
    "body_hsv_jitter",
    "body_pattern",
    "specular_max",
    "lighting",
    "background_dir",
    "background_share",
    "elevation_dist",
    "stretch_max",
)
"""The realism settings ``nvsm data synth`` has an option for (its "realism" group, in this order)."""
SHEET_OPTIONS = ("categories", "scale", "max_instances", "procedural")
"""The :class:`~nvsm.configs.synth.SynthConfig` settings ``nvsm data sheet`` has an option for."""


def car_models_given(args: argparse.Namespace) -> dict:
    """``{"car_models": ...}`` when ``--car-models`` was given, else ``{}`` (the
    :class:`nvsm.data.synth.SynthConfig` default: one source of it)."""
    return {} if args.car_models is None else {"car_models": args.car_models}


def cmd_data_install(args: argparse.Namespace) -> int:
    from nvsm.data.install import install_assets

    return install_assets(args.categories, wheels=args.wheels)


def synth_config(args: argparse.Namespace) -> SynthConfig:
    """The :class:`~nvsm.configs.synth.SynthConfig` of ``nvsm data synth``'s options: those given
    over the class's defaults."""
    kw = override_values(args, SynthConfig, SYNTH_OPTIONS + SYNTH_REALISM_OPTIONS)
    if args.elevation is not None:
        kw["elevation_mean_deg"], kw["elevation_std_deg"] = args.elevation
    return SynthConfig(**kw, **car_models_given(args))


def cmd_data_synth(args: argparse.Namespace) -> int:
    from nvsm.data.synth import build_synth

    cfg = synth_config(args)
    if cfg.procedural:
        log.warning("PROCEDURAL FALLBACK: parametric vehicles; results on it are never the benchmark")
    out = build_synth(args.out, cfg, overwrite=args.overwrite, progress=not args.no_progress)
    _write_card(out)
    return 0


def cmd_data_sheet(args: argparse.Namespace) -> int:
    import math

    from nvsm.data.card import contact_sheet
    from nvsm.data.synth import load_instances

    cfg = SynthConfig(**override_values(args, SynthConfig, SHEET_OPTIONS), **car_models_given(args))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for cat in cfg.categories:
        meshes = load_instances(cat, cfg)
        h, w = cfg.crop(cat)
        pages = math.ceil(len(meshes) / args.per_page)
        for k in range(pages):
            page = meshes[k * args.per_page : (k + 1) * args.per_page]
            name = f"{cat}.png" if pages == 1 else f"{cat}_{k + 1:02d}.png"
            contact_sheet(page, (h, w), 3000.0 * cfg.scale).save(out / name)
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
    _add_install_command(data, list(CATEGORIES))
    _add_synth_command(data)
    _add_converters(data)
    _add_split_command(data)


def _add_install_command(data, cats: list[str]) -> None:
    """``nvsm data install``: the 3D models and backgrounds."""
    p = data.add_parser("install", help="install the Debian 3D models and backgrounds (root)")
    p.add_argument("--categories", nargs="+", default=cats, choices=cats)
    p.add_argument("--wheels", default=None, help="folder holding the metadrive/smarts wheels (no network: no pip)")
    p.set_defaults(func=cmd_data_install)


def _add_synth_command(data) -> None:
    """``nvsm data synth`` and ``nvsm data sheet``: the rendered benchmark, contact sheets of its 3D models."""
    p = data.add_parser("synth", help="build the rendered benchmark")
    p.add_argument("--out", default=RENDERED_DATA)
    add_override_arguments(p, SynthConfig, SYNTH_OPTIONS)  # help texts, defaults and ranges: SynthConfig's
    g = p.add_argument_group("realism", "options toward real photographs (defaults: the benchmark as it was)")
    mean, std = SynthConfig.elevation_mean_deg, SynthConfig.elevation_std_deg
    g.add_argument(
        "--elevation",
        type=A.finite,
        nargs=2,
        default=None,
        metavar=("MEAN", "STD"),
        help=f"camera elevation prior, normal(MEAN, STD) degrees (default {mean} {std}; street photos: e.g. 7 5)",
    )
    lamps = SYNTH_REALISM_OPTIONS.index("lamps") + 1
    add_override_arguments(g, SynthConfig, SYNTH_REALISM_OPTIONS[:lamps])
    _add_car_models(p)
    add_override_arguments(g, SynthConfig, SYNTH_REALISM_OPTIONS[lamps:])
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_data_synth)
    p = data.add_parser("sheet", help="contact sheets of the 3D models")
    p.add_argument("--out", default="data/sheets")
    add_override_arguments(p, SynthConfig, SHEET_OPTIONS)
    p.add_argument("--per-page", type=int, default=12)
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
        default=SynthConfig.scale,
        help="crop scale; must match the models' data (nvsm data synth's default {}: car {}x{})".format(
            SynthConfig.scale, *SynthConfig().crop("car")
        ),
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
