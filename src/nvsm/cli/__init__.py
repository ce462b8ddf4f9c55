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

from nvsm.cli.analysis import add_analysis_commands
from nvsm.cli.args import shots as _shots  # noqa: F401  (nvsm.cli._shots: ``--shots all``)
from nvsm.cli.basic import add_basic_commands
from nvsm.cli.data import add_data_commands
from nvsm.cli.experiments import add_bench_command, add_demo_command, add_protocol_command
from nvsm.cli.serve import add_serve_command
from nvsm.cli.training import (
    add_eval_command,
    add_predict_command,
    add_train_command,
    train_config_from_args,
)

__all__ = ["EXIT_ERROR", "build_parser", "check_launch", "main", "report_error", "train_config_from_args"]

log = logging.getLogger("nvsm")


def _setup_logging(verbose: bool) -> None:
    """Log to stderr; under torchrun the ranks other than 0 log warnings and errors only, each
    line prefixed with its rank (rank 0 logs as one process does)."""
    from nvsm import dist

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
    from nvsm import dist

    if command not in DATA_PARALLEL_COMMANDS:
        dist.require_one_process(f"nvsm {command}")


def build_parser() -> argparse.ArgumentParser:
    """The ``nvsm`` parser, every command's options included; building it imports no torch (nor
    numpy, timm, ...): each command imports what it runs when it runs (tests/test_cli.py checks)."""
    ap = argparse.ArgumentParser(prog="nvsm", description="Neural View Synthesis and Matching (NeurIPS 2021)")
    ap.add_argument("-v", "--verbose", action="store_true")
    sub = ap.add_subparsers(dest="command", required=True)
    add_basic_commands(sub)
    add_data_commands(sub)
    add_train_command(sub)
    add_eval_command(sub)
    add_demo_command(sub)
    add_analysis_commands(sub)
    add_bench_command(sub)
    add_predict_command(sub)
    add_serve_command(sub)
    add_protocol_command(sub)
    return ap


EXIT_ERROR = 2
"""Exit status of a command refused or stopped by bad input (as argparse's for bad options)."""


def _user_error_types() -> tuple[type[BaseException], ...]:
    """The errors that a command reports as one line (bad input, files, the machine), not as a crash.

    The project's own classes (:class:`nvsm.data.format.DatasetError`, :class:`nvsm.io.CheckpointError`,
    :class:`nvsm.io.FolderInUseError`) are ``ValueError``; :class:`nvsm.io.WriteError` is an ``OSError``.
    """
    from nvsm.data.asset_types import AssetError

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
    args = build_parser().parse_args(argv)  # --help and bad options end here, before torch loads
    from nvsm import dist  # torch: for a command that runs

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
