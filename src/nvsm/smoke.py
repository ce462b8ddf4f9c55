"""``nvsm smoke``: a small end-to-end run of what exists (render with every backend, check that they
agree, recover a pose by render-and-compare, build a tiny rendered data set)."""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path
from typing import Any

import torch

from nvsm.data.assets import missing_requirements
from nvsm.data.format import Dataset
from nvsm.data.synth import SynthConfig, build_synth
from nvsm.geometry import Camera, make_poses, pose_error
from nvsm.io import write_json
from nvsm.mesh import category_cuboid, vertex_visibility
from nvsm.render import gl_available, render_features
from nvsm.viz import pca_rgb, save_grid

log = logging.getLogger(__name__)

__all__ = ["run_smoke", "smoke_ok"]


def _recover_pose(
    mesh, feats: torch.Tensor, gt: torch.Tensor, grid: Camera, backend: str, steps: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Render-and-compare on rendered features: the best of 12 azimuths, then ``steps`` Adam steps on
    the angles towards the feature map of the pose ``gt (1, 4)``; returns the starting pose ``(4,)``
    and the pose found ``(1, 4)``."""
    target = render_features(mesh.vertices, mesh.faces, feats, gt, grid, backend=backend).features.detach()
    init = make_poses(torch.arange(12) * (2 * math.pi / 12), math.radians(10), 0.0, 5.0)
    with torch.no_grad():
        cand = render_features(mesh.vertices, mesh.faces, feats, init, grid, backend=backend).features
        score = (cand * target).sum(-1).mean((1, 2))
    start = init[score.argmax()].clone()
    angles = start[:3].clone().requires_grad_(True)
    opt = torch.optim.Adam([angles], lr=0.02)
    for _ in range(steps):
        p = torch.cat([angles, start[3:]])[None]
        out = render_features(mesh.vertices, mesh.faces, feats, p, grid, backend=backend).features
        loss = 1.0 - (out * target).sum(-1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return start, torch.cat([angles.detach(), start[3:]])[None]


def run_smoke(
    out: str | Path = "runs/smoke", steps: int = 100, seed: int = 0, skip_data: bool = False
) -> dict[str, Any]:
    """Render the car cuboid's features from several views with every backend, check that the
    backends agree, recover a pose by render-and-compare on the rendered features and (unless
    ``skip_data``) build a tiny rendered car set; writes ``smoke.json`` and ``smoke_views.png`` into
    ``out`` and returns the report (:func:`smoke_ok` says whether it passes its checks)."""
    t0 = time.perf_counter()
    torch.manual_seed(seed)
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    mesh = category_cuboid("car")
    crop = Camera.canonical((256, 672))  # NeMo's car crop: focal 3000, distance 5
    grid = crop.for_stride(8)  # its stride-8 feature grid, 32 x 84
    w = torch.randn(3, 64) * 3.0
    feats = torch.nn.functional.normalize(
        torch.cat([torch.sin(mesh.vertices @ w), torch.cos(mesh.vertices @ w)], 1), dim=1
    )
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
    start, pred = _recover_pose(mesh, feats, gt, grid, backend, steps)

    # the data pipeline: a tiny rendered car set (the Debian models if installed, else procedural)
    if not skip_data:
        procedural = bool(missing_requirements(["car"]))
        if procedural:
            log.warning("Debian car models not installed (nvsm data install): smoke-testing the procedural fallback")
        cfg = SynthConfig(categories=("car",), n_train=8, n_test=2, scale=0.25, seed=seed, procedural=procedural)
        ds = Dataset(build_synth(out_dir / "data", cfg, overwrite=True, progress=False))
        report["data"] = {
            "source": ds.meta["source"],
            "splits": ds.meta["categories"]["car"]["splits"],
            "path": str(ds.root),
        }
    report["pose_recovery"] = {
        "backend": backend,
        "initial_error_deg": math.degrees(pose_error(start[None], gt).item()),
        "final_error_deg": math.degrees(pose_error(pred, gt).item()),
        "steps": steps,
    }
    imgs = list(pca_rgb(renders[backend].features, renders[backend].mask))
    titles = [f"az {math.degrees(a):.0f}" for a in az.tolist()]
    png = save_grid(imgs, out_dir / "smoke_views.png", titles, cols=4, scale=2.5)
    report["seconds"] = time.perf_counter() - t0
    report["figure"] = str(png)
    write_json(out_dir / "smoke.json", report, "smoke report")
    log.info("wrote %s and %s", out_dir / "smoke.json", png)
    return report


def smoke_ok(report: dict[str, Any]) -> bool:
    """Whether a :func:`run_smoke` report passes: the pose recovered within 2 degrees and, with two
    backends, their coverage differing on under 0.5% of the cells."""
    return report["pose_recovery"]["final_error_deg"] < 2.0 and (
        "agreement" not in report or report["agreement"]["coverage_mismatch_fraction"] < 0.005
    )
