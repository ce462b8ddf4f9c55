"""The ``nvsm`` console script: one command with subcommands.

    nvsm info                 versions, threads, and which rasteriser backends work here
    nvsm smoke [--out DIR]    a small end-to-end run of what exists (render, agree, recover a pose)
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import platform
import sys
import time
from pathlib import Path

log = logging.getLogger("nvsm")


def _setup_logging(verbose: bool) -> None:
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s")


def cmd_info(args: argparse.Namespace) -> int:
    import torch

    import nvsm
    from nvsm.render import _GL_FAILED, get_rasterizer, gl_available

    gl = gl_available()
    info = {
        "nvsm": nvsm.__version__,
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "cuda_available": torch.cuda.is_available(),
        "gl_backend": gl,
        "gl_renderer": get_rasterizer("gl").renderer if gl else None,
        "gl_error": None if gl else _GL_FAILED,
    }
    print(json.dumps(info, indent=2))
    return 0


def cmd_smoke(args: argparse.Namespace) -> int:
    """Render the car cuboid's features from several views with every backend, check that the
    backends agree, and recover a pose by render-and-compare on the rendered features."""
    import torch

    from nvsm.geometry import Camera, make_poses, pose_error
    from nvsm.mesh import category_cuboid, vertex_visibility
    from nvsm.render import gl_available, render_features
    from nvsm.viz import pca_rgb, save_grid

    t0 = time.perf_counter()
    torch.manual_seed(args.seed)
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    mesh = category_cuboid("car")
    crop = Camera.canonical((256, 672))  # NeMo's car crop: focal 3000, distance 5
    grid = crop.for_stride(8)  # its stride-8 feature grid, 32 x 84
    w = torch.randn(3, 64) * 3.0
    feats = torch.nn.functional.normalize(torch.cat([torch.sin(mesh.vertices @ w), torch.cos(mesh.vertices @ w)], 1), dim=1)
    az = torch.arange(8) * (2 * math.pi / 8)
    poses = make_poses(az, math.radians(15), 0.0, 5.0)
    backends = ["torch"] + (["gl"] if gl_available() else [])
    renders = {}
    for b in backends:
        renders[b] = render_features(mesh.vertices, mesh.faces, feats, poses, grid, backend=b)
    report: dict = {"mesh": {"vertices": mesh.n_vertices, "faces": mesh.n_faces}, "backends": backends}
    if "gl" in renders:
        a, g = renders["torch"], renders["gl"]
        same = a.face_idx == g.face_idx
        report["agreement"] = {
            "coverage_mismatch_fraction": float((a.mask != g.mask).float().mean()),
            "max_feature_diff_where_faces_agree": float((a.features - g.features).abs()[same].max()),
        }
    vis = vertex_visibility(mesh, poses, crop)
    report["visible_vertices_per_view"] = vis.sum(1).tolist()

    # render-and-compare: recover a known pose from its rendered feature map
    backend = backends[-1]
    gt = make_poses(math.radians(40), math.radians(15), math.radians(5), 5.0)
    target = render_features(mesh.vertices, mesh.faces, feats, gt, grid, backend=backend).features.detach()
    init = make_poses(torch.arange(12) * (2 * math.pi / 12), math.radians(10), 0.0, 5.0)
    with torch.no_grad():
        cand = render_features(mesh.vertices, mesh.faces, feats, init, grid, backend=backend).features
        score = (cand * target).sum(-1).mean((1, 2))
    start = init[score.argmax()].clone()
    angles = start[:3].clone().requires_grad_(True)
    opt = torch.optim.Adam([angles], lr=0.02)
    for _ in range(args.steps):
        p = torch.cat([angles, start[3:]])[None]
        out = render_features(mesh.vertices, mesh.faces, feats, p, grid, backend=backend).features
        loss = 1.0 - (out * target).sum(-1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    pred = torch.cat([angles.detach(), start[3:]])[None]
    report["pose_recovery"] = {
        "backend": backend,
        "initial_error_deg": math.degrees(pose_error(start[None], gt).item()),
        "final_error_deg": math.degrees(pose_error(pred, gt).item()),
        "steps": args.steps,
    }
    imgs = list(pca_rgb(renders[backend].features, renders[backend].mask))
    titles = [f"az {math.degrees(a):.0f}" for a in az.tolist()]
    png = save_grid(imgs, out_dir / "smoke_views.png", titles, cols=4, scale=2.5)
    report["seconds"] = time.perf_counter() - t0
    report["figure"] = str(png)
    (out_dir / "smoke.json").write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps(report, indent=2))
    log.info("wrote %s and %s", out_dir / "smoke.json", png)
    ok = report["pose_recovery"]["final_error_deg"] < 2.0 and (
        "agreement" not in report or report["agreement"]["coverage_mismatch_fraction"] < 0.005
    )
    if not ok:
        log.error("smoke run failed its checks")
    return 0 if ok else 1


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="nvsm", description="Neural View Synthesis and Matching (NeurIPS 2021)")
    ap.add_argument("-v", "--verbose", action="store_true")
    sub = ap.add_subparsers(dest="command", required=True)
    p = sub.add_parser("info", help="versions and available backends")
    p.set_defaults(func=cmd_info)
    p = sub.add_parser("smoke", help="small end-to-end run of what exists")
    p.add_argument("--out", default="runs/smoke")
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_smoke)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    _setup_logging(args.verbose)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
