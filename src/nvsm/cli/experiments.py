"""``nvsm demo``, ``nvsm bench`` and ``nvsm kitti-protocol``: the experiments, each with its report
(the commands' options; each command imports what it runs when it runs)."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from nvsm.configs.demo import demo_data
from nvsm.configs.kitti_protocol import METHODS as PROTOCOL_METHODS
from nvsm.configs.kitti_protocol import PROFILE_NAMES as PROTOCOL_PROFILES
from nvsm.configs.kitti_protocol import SHOTS as PROTOCOL_SHOTS
from nvsm.configs.launch import EXECUTORS

log = logging.getLogger("nvsm")


def cmd_demo(args: argparse.Namespace) -> int:
    from nvsm.demo import run_demo
    from nvsm.demo_real import run_demo_real
    from nvsm.train import check_device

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


def add_demo_command(sub) -> None:
    """``nvsm demo``."""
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
        "--data",
        default=None,
        help=f"dataset (default: {demo_data('default')}; with --quick {demo_data('quick')}, with --real --quick "
        f"{demo_data('quick', real=True)}: each a small set of its own; built if missing)",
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
    """``nvsm kitti-protocol``: the paper's KITTI few-shot protocol (nvsm.kitti_protocol)."""
    p = sub.add_parser("kitti-protocol", help="NeMo and NVSM from 7/20/50 labelled real cars, on held-out cars")
    p.add_argument("--data", required=True, help="converted KITTI cars (nvsm data kitti): car/train and car/test")
    p.add_argument("--out", default="runs/kitti-protocol")
    p.add_argument("--shots", type=int, nargs="+", default=list(PROTOCOL_SHOTS))
    p.add_argument("--methods", nargs="+", default=list(PROTOCOL_METHODS), choices=PROTOCOL_METHODS)
    p.add_argument("--extra-labelled", nargs="+", default=[], metavar="DATA", help="e.g. rendered labels (same scale)")
    p.add_argument("--extra-unlabelled", nargs="+", default=[], metavar="DATA[:SPLIT]", help="more pool images")
    p.add_argument("--profile", choices=sorted(PROTOCOL_PROFILES), default="default")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_kitti_protocol)
