"""Pictures people would rather look at than read: feature maps as RGB, image grids, cuboids drawn on
crops, and the plot of an NVSM run's pseudo-labels per EM round (:func:`plot_em`)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from nvsm.geometry import project_camera_points, project_points


def pca_rgb(features: torch.Tensor, mask: torch.Tensor | None = None, basis: torch.Tensor | None = None) -> np.ndarray:
    """Project features onto their first three principal components and map them to RGB.

    Args:
        features: ``(B, H, W, D)`` (channels last, as the renderer returns) feature maps.
        mask: ``(B, H, W)`` bool; the PCA is fitted on these pixels, others are drawn black.
        basis: optional ``(D, 3)`` projection to reuse (e.g. the one fitted on the mesh features).

    Returns:
        ``(B, H, W, 3)`` uint8 images.
    """
    f = features.detach().float().cpu()
    b, h, w, d = f.shape
    m = torch.ones(b, h, w, dtype=torch.bool) if mask is None else mask.detach().cpu().bool()
    x = f[m]
    if x.shape[0] < 3:
        return np.zeros((b, h, w, 3), dtype=np.uint8)
    mean = x.mean(0)
    if basis is None:
        _, _, v = torch.linalg.svd(x - mean, full_matrices=False)
        basis = v[:3].T
    y = (f - mean) @ basis  # (B, H, W, 3)
    ym = y[m]
    lo, hi = ym.quantile(0.01, dim=0), ym.quantile(0.99, dim=0)
    rgb = ((y - lo) / (hi - lo).clamp_min(1e-8)).clamp(0, 1)
    rgb[~m] = 0
    return (rgb.numpy() * 255).astype(np.uint8)


def save_grid(
    images: Sequence[np.ndarray],
    path: str | Path,
    titles: Sequence[str] | None = None,
    cols: int = 4,
    scale: float = 2.0,
) -> Path:
    """Save images ``(H, W[, 3])`` as one titled grid PNG (matplotlib, no display needed)."""
    import matplotlib  # imported on use: about a second of start-up that only plots need

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(images)
    cols = min(cols, n)
    rows = (n + cols - 1) // cols
    h, w = images[0].shape[:2]
    fig, axes = plt.subplots(
        rows,
        cols,
        figsize=(cols * scale * w / max(h, w) * 1.6, rows * scale * h / max(h, w) * 1.6 + 0.3),
        squeeze=False,
    )
    for i, ax in enumerate(axes.flat):
        ax.axis("off")
        if i < n:
            ax.imshow(images[i], cmap=None if images[i].ndim == 3 else "gray", interpolation="nearest")
            if titles:
                ax.set_title(titles[i], fontsize=8)
    return save_figure(fig, path)


def save_figure(fig, path: str | Path, dpi: int = 110) -> Path:
    """``tight_layout``, save as PNG (creating the folder) and close a matplotlib figure."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


CUBOID_EDGES = [(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1]
"""Edges of :func:`cuboid_corners`' 8 corners (index bits: x, y, z)."""


def cuboid_corners(ranges) -> torch.Tensor:
    """The 8 corners ``(8, 3)`` of the cuboid ``((x0, x1), (y0, y1), (z0, z1))``; corner ``i`` takes
    ``x1`` if bit 2 of ``i`` is set, ``y1`` if bit 1 is, ``z1`` if bit 0 is."""
    (x0, x1), (y0, y1), (z0, z1) = ranges
    return torch.tensor([[x, y, z] for x in (x0, x1) for y in (y0, y1) for z in (z0, z1)], dtype=torch.float64)


def draw_cuboid_edges(image, uv, colour=(255, 40, 40), width: int = 2, visible=None):
    """Draw the cuboid's edges from its corners' pixel coordinates ``uv (8, 2)`` over a copy of a
    ``PIL.Image``; the front face (``y = y0``, the object's front) in green so the azimuth can be read.
    Edges with a corner whose ``visible`` entry is false (e.g. behind the camera) are skipped."""
    from PIL import ImageDraw

    uv = [tuple(map(float, p)) for p in np.asarray(uv, dtype=np.float64)]
    img = image.convert("RGB").copy()
    d = ImageDraw.Draw(img)
    for a, b in CUBOID_EDGES:
        if visible is not None and not (visible[a] and visible[b]):
            continue
        if not all(math.isfinite(x) and abs(x) < 1e6 for x in uv[a] + uv[b]):
            continue
        front = ((a >> 1) & 1) == 0 and ((b >> 1) & 1) == 0  # both corners on y = y0
        d.line([uv[a], uv[b]], fill=(40, 220, 40) if front else colour, width=width)
    return img


def draw_cuboid(image, ranges, pose, camera, colour=(255, 40, 40), width: int = 2):
    """Draw the edges of the cuboid ``ranges`` at ``pose`` (``(4,)`` radians) over a ``PIL.Image``
    seen by ``camera`` (e.g. a normalised crop's); the front face in green."""
    pose = torch.as_tensor(pose, dtype=torch.float64).reshape(1, 4)
    uv, _ = project_points(cuboid_corners(ranges), pose, camera, check_depth=False)
    return draw_cuboid_edges(image, uv[0].numpy(), colour, width)


def draw_cuboid_in_camera(image, ranges, rotation, translation, camera, box=None, colour=(255, 40, 40), width: int = 2):
    """Draw the cuboid posed in a photo's camera frame over the photo (and the box, in yellow).

    Args:
        image: the photo, a ``PIL.Image``.
        ranges: the cuboid ``((x0, x1), (y0, y1), (z0, z1))`` in object units.
        rotation: ``(3, 3)`` object-to-camera rotation, translation: ``(3,)`` object centre, both in
            the photo's camera frame with PASCAL3D+ axes (:class:`nvsm.api.PosePrediction`).
        camera: the photo's :class:`~nvsm.geometry.Camera`.
        box: optional ``(x0, y0, x1, y1)`` drawn as a rectangle.
    """
    from PIL import ImageDraw

    xc = cuboid_corners(ranges) @ torch.as_tensor(np.asarray(rotation), dtype=torch.float64).T
    xc = xc + torch.as_tensor(np.asarray(translation), dtype=torch.float64)
    uv, depth = project_camera_points(xc, camera)
    img = image.convert("RGB")
    if box is not None:
        img = img.copy()
        ImageDraw.Draw(img).rectangle([float(b) for b in box], outline=(255, 220, 0), width=max(1, width - 1))
    return draw_cuboid_edges(img, uv.numpy(), colour, width, visible=(depth > 1e-6).tolist())


def plot_em(rows: Sequence[dict[str, Any]], path: str | Path, title: str = "") -> Path:
    """The EM plot: pseudo-labelled images per round (bars) and, where ground truth exists, their
    accuracy within pi/6 and median error (lines)."""
    import matplotlib  # imported on use: about a second of start-up that only plots need

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    r = [row["round"] for row in rows]
    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    ax.bar(r, [row["n_pseudo"] for row in rows], color="#9ecae1", label="pseudo-labelled images")
    ax.set_xlabel("EM round (synthesis half-range in degrees)")
    ax.set_xticks(r, [f"{row['round']}\n({row['range_deg']:.0f})" for row in rows])
    ax.set_ylabel("pseudo-labelled images")
    if rows and rows[0].get("pool"):
        ax.set_ylim(0, rows[0]["pool"])
    ax2 = ax.twinx()
    if any(row.get("pseudo_acc_pi_6") is not None for row in rows):
        acc = [100 * row["pseudo_acc_pi_6"] if row.get("pseudo_acc_pi_6") is not None else float("nan") for row in rows]
        med = [
            row.get("pseudo_median_error_deg") if row.get("pseudo_median_error_deg") is not None else float("nan")
            for row in rows
        ]
        ax2.plot(r, acc, "o-", color="#d62728", label="accuracy within pi/6 (%)")
        ax2.plot(r, med, "s--", color="#555555", label="median error (deg)")
        ax2.axhline(80, color="#d62728", lw=0.6, ls=":")
        ax2.set_ylim(0, 100)
        ax2.set_ylabel("% / degrees")
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, loc="lower right", fontsize=8)
    ax.set_title(title or "NVSM pseudo-labels per EM round", fontsize=10)
    return save_figure(fig, path)
