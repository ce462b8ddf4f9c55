"""The paper's analyses as functions with plots: matching quality (section 4.3), PCA of features and
mesh features (section 4.4) and qualitative overlays of predicted poses.

* :func:`matching_quality`: for each of ``n_anchors`` anchor images, mesh features from that one
  image (eq. 1), synthesized views at azimuth offsets (-60..60 degrees by default, elevation and
  in-plane rotation kept), the ``top`` best-matching other images of the pool retrieved by the
  E-step's matching (:class:`nvsm.nvsm.EStep`), and the mean rotation error between the synthesized
  pose and the retrieved images' true poses. Curves (mean over anchors) for every feature extractor given, e.g.
  the ImageNet trunk and a trained model: the paper's figure 4(a). Errors in degrees.
* :func:`pca_figure`: an image, its feature map in PCA colours, and the learned mesh features
  rendered at its pose with the same PCA basis (figure 5).
* :func:`overlay_figure`: test crops with the cuboid drawn at the ground truth and at each method's
  prediction.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from nvsm.data.format import Annotation, Split
from nvsm.data.images import PoseImages
from nvsm.evaluation import extract
from nvsm.geometry import make_poses, pose_error
from nvsm.nvsm import EStep, NVSMConfig
from nvsm.render import render_features
from nvsm.viz import draw_cuboid, pca_rgb, save_figure, save_grid

log = logging.getLogger(__name__)


@torch.no_grad()
def matching_quality(
    features: Mapping[str, Callable[[torch.Tensor], torch.Tensor]],
    split: Split,
    mesh,
    crop_camera,
    records: Sequence[Annotation] | None = None,
    n_anchors: int = 20,
    offsets_deg: Sequence[float] = tuple(range(-60, 61, 10)),
    top: int = 3,
    region: str = NVSMConfig.region,
    seed: int = 0,
    progress: bool = True,
) -> dict[str, Any]:
    """Rotation error of the top-``top`` retrieved images against the azimuth offset of the
    synthesized view, per feature extractor (section 4.3).

    Args:
        features: name -> function ``(B, 3, H, W) in [0, 1] -> (B, C, H/8, W/8)`` unit features.
        split: the images' split; ``records`` (default: all of it) is the pool, anchors included
            (an anchor is never retrieved for itself).
        mesh, crop_camera: the cuboid and the crop camera (the model's).
        n_anchors: anchors drawn at random (seeded) from the pool.

    Returns:
        ``{"offsets_deg", "n_anchors", "pool", "top", "curves": {name: [mean error per offset]},
        "median_curves": {name: [median over anchors and retrievals]}, "per_anchor": {name:
        [[mean error of the top per offset] per anchor]}, "anchors": [ids]}``. The mean (the
        paper's figure) is dominated by front/back confusions (errors near 180 degrees); the median
        shows the typical retrieval.

    Raises:
        ValueError: a pool with fewer than ``top + 1`` images.
    """
    recs = list(records) if records is not None else list(split.records)
    if len(recs) < top + 1:
        raise ValueError(f"matching_quality: a pool of {len(recs)} images is too small for top-{top} retrieval")
    rng = np.random.default_rng(seed)
    anchors = sorted(rng.choice(len(recs), size=min(n_anchors, len(recs)), replace=False).tolist())
    data = PoseImages(split, recs)
    gt = torch.tensor([r.pose for r in recs], dtype=torch.float64)
    offs = torch.tensor([math.radians(o) for o in offsets_deg], dtype=torch.float64)
    es = EStep(NVSMConfig(region=region), mesh, crop_camera, stride=8)
    curves, medians, per_anchor = {}, {}, {}
    for name, fn in features.items():
        fm = extract(fn, data, progress=progress, desc=f"matching: {name} features")
        errs = []
        for a in anchors:
            sigma, _ = es.mesh_features(
                fm[a : a + 1], gt[a : a + 1], torch.tensor([recs[a].principal], dtype=torch.float64)
            )
            p = gt[a]
            poses = make_poses(
                torch.remainder(p[0] + offs, 2 * math.pi),
                p[1].expand_as(offs),
                p[2].expand_as(offs),
                5.0,
                dtype=torch.float32,
            )
            sc = es.match(sigma, poses, fm)
            sc[:, a] = float("-inf")
            idx = sc.topk(top, dim=1).indices  # (O, top)
            e = pose_error(poses.double()[:, None].expand(-1, top, -1).reshape(-1, 4), gt[idx.reshape(-1)]).reshape(
                len(offs), top
            )
            errs.append(np.degrees(e.numpy()))  # (O, top)
        errs = np.stack(errs)  # (anchors, O, top)
        per_anchor[name] = errs.mean(2).tolist()
        curves[name] = errs.mean((0, 2)).tolist()
        medians[name] = np.median(errs.transpose(1, 0, 2).reshape(len(offs), -1), axis=1).tolist()
    return {
        "offsets_deg": list(map(float, offsets_deg)),
        "n_anchors": len(anchors),
        "pool": len(recs),
        "top": top,
        "region": region,
        "anchors": [recs[a].id for a in anchors],
        "curves": curves,
        "median_curves": medians,
        "per_anchor": per_anchor,
    }


def plot_matching(result: Mapping[str, Any], path: str | Path, title: str = "") -> Path:
    """The matching-quality plot: mean rotation error of the retrieved images vs the azimuth offset."""
    import matplotlib  # imported on use: about a second of start-up that only plots need

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10.0, 3.8), sharey=True)
    colours = ["#d62728", "#1f77b4", "#2ca02c", "#9467bd", "#ff7f0e"]
    for ax, key, label in ((axes[0], "curves", "mean"), (axes[1], "median_curves", "median")):
        for i, (name, ys) in enumerate(result.get(key, {}).items()):
            ax.plot(result["offsets_deg"], ys, "o-", color=colours[i % len(colours)], label=name)
        ax.set_xlabel("azimuth offset of the synthesized view (deg)")
        ax.set_title(f"{label} rotation error of the top-{result['top']}", fontsize=9)
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("degrees")
    axes[0].legend(fontsize=8)
    fig.suptitle(title or f"Matching quality ({result['n_anchors']} anchors, pool {result['pool']})", fontsize=10)
    return save_figure(fig, path)


@torch.no_grad()
def pca_figure(model, split: Split, records: Sequence[Annotation], path: str | Path) -> Path:
    """For each record: the crop, its features in PCA colours, and the model's mesh features rendered
    at the record's pose in the same colours (the PCA is fitted on the mesh features, as figure 5)."""
    model.eval()
    data = PoseImages(split, records)
    x = torch.stack([data[i][0] for i in range(len(records))])
    fm = model.features(x).permute(0, 2, 3, 1)  # (B, h, w, D)
    poses = torch.tensor([r.pose for r in records], dtype=torch.float32)
    seen = model.memory.count > 0
    sigma = torch.where(seen[:, None], model.memory.features, torch.zeros_like(model.memory.features))
    ren = render_features(model.vertices, model.faces, sigma, poses, model.grid_camera())
    mf = sigma[seen]
    mean = mf.mean(0)
    _, _, v = torch.linalg.svd(mf - mean, full_matrices=False)
    basis = v[:3].T
    rgb_img = pca_rgb(fm, None, basis)
    rgb_mesh = pca_rgb(ren.features, ren.mask, basis)
    tiles, titles = [], []
    for i, r in enumerate(records):
        big = lambda a: np.kron(a, np.ones((8, 8, 1), dtype=np.uint8))  # noqa: E731  cell -> 8x8 pixels
        tiles += [data.image(i), big(rgb_img[i]), big(rgb_mesh[i])]
        titles += [f"{r.id}", "features (PCA)", "mesh features at the pose (PCA)"]
    return save_grid(tiles, path, titles, cols=3)


def overlay_figure(
    split: Split,
    records: Sequence[Annotation],
    predictions: Mapping[str, Mapping[str, Sequence[float]]],
    ranges,
    camera_fn,
    path: str | Path,
    cols: int = 4,
) -> Path:
    """Crops with the cuboid at each method's predicted pose (one tile per record and method; the
    ground truth in the first tile of each record). ``predictions``: method -> record id -> pose."""
    tiles, titles = [], []
    for r in records:
        img = split.load_image(r)
        cam = camera_fn(torch.tensor(r.principal, dtype=torch.float64))
        tiles.append(np.asarray(draw_cuboid(img, ranges, r.pose, cam, colour=(255, 255, 255))))
        titles.append(f"{r.id} ground truth")
        for name, preds in predictions.items():
            p = preds.get(r.id)
            if p is None:
                continue
            err = math.degrees(
                float(
                    pose_error(torch.tensor([p], dtype=torch.float64), torch.tensor([r.pose], dtype=torch.float64))[0]
                )
            )
            tiles.append(np.asarray(draw_cuboid(img, ranges, p, camera_fn(None))))
            titles.append(f"{name}: {err:.0f} deg")
    return save_grid(tiles, path, titles, cols=cols)
