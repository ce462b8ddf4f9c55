"""``nvsm demo``, ``nvsm bench`` and ``nvsm kitti-protocol``: the experiments, each with its report
(the commands' options; each command imports what it runs when it runs)."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from nvsm.configs.demo import DEMO_OPTIONS, DemoSettings
from nvsm.configs.kitti_protocol import PROTOCOL_OPTIONS, ProtocolSettings
from nvsm.configs.launch import EXECUTORS
from nvsm.settings import add_override_arguments, override_values

log = logging.getLogger("nvsm")


def demo_settings(args: argparse.Namespace) -> DemoSettings:
    """The :class:`~nvsm.configs.demo.DemoSettings` of ``nvsm demo``'s options: those given over the
    class's defaults."""
    return DemoSettings(**override_values(args, DemoSettings, DEMO_OPTIONS))


def cmd_demo(args: argparse.Namespace) -> int:
    from nvsm.demo import run_demo
    from nvsm.demo_real import run_demo_real
    from nvsm.train import check_device

    s = demo_settings(args)
    if s.real and s.device != DemoSettings.device:
        log.error("--device: nvsm demo --real runs on the CPU; --device is for the rendered-car demo")
        return 2
    if s.real:
        report = run_demo_real(
            out=s.out,
            data=s.data,
            real_pool=s.real_pool,
            quick=s.quick,
            seed=s.seed,
            progress=not args.no_progress,
        )
        print(Path(report).read_text())
        print(f"report: {report}")
        return 0
    if s.real_pool is not None:
        log.error("--real-pool: for nvsm demo --real only")
        return 2
    check_device(s.device, "--device")
    report = run_demo(
        out=s.out,
        data=s.data,
        quick=s.quick,
        shots=s.shots,
        seed=s.seed,
        progress=not args.no_progress,
        device=s.device,
    )
    print(Path(report).read_text())
    print(f"report: {report}")
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from nvsm.bench import BenchConfig, parse_devices, run_bench, write_tables
    from nvsm.io import read_json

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


def cmd_kitti_protocol(args: argparse.Namespace) -> int:
    import sys

    from nvsm.kitti_protocol import run_protocol

    s = ProtocolSettings(**override_values(args, ProtocolSettings, PROTOCOL_OPTIONS))
    report = run_protocol(
        args.data,
        s.out,
        shots=s.shots,
        methods=s.methods,
        extra_labelled=s.extra_labelled,
        extra_unlabelled=s.extra_unlabelled,
        seed=s.seed,
        profile=s.profile,
        progress=not args.no_progress,
        command="nvsm kitti-protocol " + " ".join(sys.argv[2:]),
    )
    print(Path(report).read_text())
    return 0


def add_demo_command(sub) -> None:
    """``nvsm demo``: its options are :class:`~nvsm.configs.demo.DemoSettings`'s (help texts, defaults, ranges)."""
    p = sub.add_parser(
        "demo", help=f"NVSM vs NeMo from {DemoSettings.shots} labels on the rendered cars, with a report"
    )
    add_override_arguments(p, DemoSettings, DEMO_OPTIONS)
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_demo)


def add_bench_command(sub) -> None:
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


def add_protocol_command(sub) -> None:
    """``nvsm kitti-protocol``: the paper's KITTI few-shot protocol (nvsm.kitti_protocol); its options
    besides ``--data`` are :class:`~nvsm.configs.kitti_protocol.ProtocolSettings`'s."""
    shots = "/".join(map(str, ProtocolSettings.shots))
    p = sub.add_parser("kitti-protocol", help=f"NeMo and NVSM from {shots} labelled real cars, on held-out cars")
    p.add_argument("--data", required=True, help="converted KITTI cars (nvsm data kitti): car/train and car/test")
    add_override_arguments(p, ProtocolSettings, PROTOCOL_OPTIONS)
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_kitti_protocol)
