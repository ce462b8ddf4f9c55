"""``nvsm info`` and ``nvsm smoke``: what this machine has, and a small end-to-end run."""

from __future__ import annotations

import argparse
import logging

log = logging.getLogger("nvsm")


def cmd_info(args: argparse.Namespace) -> int:
    import platform

    import torch

    from nvsm.io import json_text
    from nvsm.render import get_rasterizer, gl_available, gl_error
    from nvsm.version import __version__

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
    from nvsm.io import json_text
    from nvsm.smoke import run_smoke, smoke_ok

    report = run_smoke(args.out, steps=args.steps, seed=args.seed, skip_data=args.skip_data)
    print(json_text(report, indent=2))
    if not smoke_ok(report):
        log.error("smoke run failed its checks")
        return 1
    return 0


def add_basic_commands(sub) -> None:
    """``nvsm info`` and ``nvsm smoke``."""
    p = sub.add_parser("info", help="versions and available backends")
    p.set_defaults(func=cmd_info)
    p = sub.add_parser("smoke", help="small end-to-end run of what exists")
    p.add_argument("--out", default="runs/smoke")
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--skip-data", action="store_true", help="skip the tiny rendered-data build")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_smoke)
