"""``nvsm serve``: a local web page to try a run on photos (the command's options; it imports what it
runs when it runs)."""

from __future__ import annotations

import argparse
import logging

from nvsm.configs.detect import DetectConfig
from nvsm.configs.serve import ServeConfig
from nvsm.settings import add_arguments, given_options

log = logging.getLogger("nvsm")


def cmd_serve(args: argparse.Namespace) -> int:
    from nvsm.api import load_run
    from nvsm.app import require_flask, serve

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


def add_serve_command(sub) -> None:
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
