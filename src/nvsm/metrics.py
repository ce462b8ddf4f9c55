r"""Coarse viewpoint metrics: 8 azimuth bins of 45 degrees (PASCAL3D+'s convention).

Photos labelled only with a coarse viewpoint ("front_left", "rear", ...) are scored by the bin of
the predicted azimuth against the labelled bin.

**Bins.** Azimuth in PASCAL3D+'s convention (:mod:`nvsm.geometry`: 0 = the camera sees the object's
front, 90 = it sees the object's left side). Bin ``k`` (``k = 0..7``) is centred on ``45 k`` degrees
and is **half-open**, covering ``[45 k - 22.5, 45 k + 22.5)`` degrees modulo 360, so every azimuth has
exactly one bin: 22.5 degrees goes to ``front_left`` (bin 1), 337.5 to ``front`` (bin 0), 359 and
-1 to ``front``. Names (:data:`VIEWPOINTS`), in bin order::

    0 front  1 front_left  2 left  3 rear_left  4 rear  5 rear_right  6 right  7 front_right

"front_left" shows the vehicle's front and its own left side.

**Confusions** (of a labelled bin ``k`` with a predicted bin ``j != k``):

* *front/back*: ``j`` is ``k`` mirrored front to back, azimuth ``a -> 180 - a`` (front <-> rear,
  front_left <-> rear_left, front_right <-> rear_right; left and right are their own mirror);
* *left/right*: ``j`` is ``k`` mirrored left to right, ``a -> 360 - a`` (front_left <-> front_right,
  rear_left <-> rear_right, left <-> right; front and rear are their own mirror);
* *opposite*: ``j = k + 4`` (both mirrors: front_left <-> rear_right, front <-> rear, left <-> right).

Front <-> rear and left <-> right are both a front/back (resp. left/right) mirror and an opposite;
they count in each.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

VIEWPOINTS: tuple[str, ...] = ("front", "front_left", "left", "rear_left", "rear", "rear_right", "right", "front_right")
"""The 8 coarse viewpoints, in bin order: bin ``k`` is centred on azimuth ``45 k`` degrees."""

BIN_DEG = 45.0
"""Width of a viewpoint bin in degrees."""


def viewpoint_bin(azimuth: float | Sequence[float] | np.ndarray) -> np.ndarray:
    """The 8-bin index of azimuths given in **radians** (any real value; wrapped modulo 2 pi).

    Bin ``k`` covers ``[45 k - 22.5, 45 k + 22.5)`` degrees (half-open). Returns an int64 array of
    the input's shape (a 0-d array for a scalar).

    Raises:
        ValueError: a non-finite azimuth.
    """
    a = np.asarray(azimuth, dtype=np.float64)
    if not np.isfinite(a).all():
        raise ValueError("azimuth: must be finite")
    deg = np.degrees(a)
    # round to 1e-9 degrees first so that exact edges such as radians(22.5) land in the upper bin
    shifted = np.round(np.mod(deg + BIN_DEG / 2, 360.0), 9)
    return (np.floor(shifted / BIN_DEG).astype(np.int64)) % len(VIEWPOINTS)


def viewpoint_index(name: str) -> int:
    """The bin of a viewpoint name (:data:`VIEWPOINTS`).

    Raises:
        ValueError: an unknown name.
    """
    try:
        return VIEWPOINTS.index(name)
    except ValueError:
        raise ValueError(f"viewpoint: unknown {name!r}; known: {list(VIEWPOINTS)}") from None


def viewpoint_centre(name: str) -> float:
    """The azimuth (radians) at the centre of a named bin (``front_left`` -> ``pi / 4``)."""
    return math.radians(BIN_DEG * viewpoint_index(name))


def front_back_mirror(k: int | np.ndarray) -> np.ndarray:
    """Bin ``k`` mirrored front to back (azimuth ``180 - a``): ``(4 - k) mod 8``."""
    return np.mod(4 - np.asarray(k), 8)


def left_right_mirror(k: int | np.ndarray) -> np.ndarray:
    """Bin ``k`` mirrored left to right (azimuth ``360 - a``): ``(8 - k) mod 8``."""
    return np.mod(8 - np.asarray(k), 8)


def coarse_viewpoint_metrics(pred_azimuth: Sequence[float] | np.ndarray, labels: Sequence[str]) -> dict[str, Any]:
    """8-bin viewpoint accuracy of predicted azimuths against coarse labels.

    Args:
        pred_azimuth: ``(N,)`` predicted azimuths in radians; a non-finite prediction (a failed
            estimate) counts as wrong and is left out of the confusion matrix (``n_failed``).
        labels: ``(N,)`` viewpoint names (:data:`VIEWPOINTS`).

    Returns:
        A JSON-ready dict: ``n``, ``n_failed``, ``accuracy`` (fraction in the labelled bin),
        ``per_view`` ``{name: {"n", "accuracy"}}`` for the labelled views present,
        ``confusion`` (8 x 8 counts, rows = labelled bin, columns = predicted bin, order
        :data:`VIEWPOINTS`), ``predicted`` (counts per predicted bin), and, for each confusion kind
        (``front_back``, ``left_right``, ``opposite``, see the module docstring), its share of all
        images (``<kind>``) and of the misses (``<kind>_of_misses``; 0 when there is no miss),
        ``majority_accuracy`` (always answering the commonest label) and ``chance`` (1/8).

    Raises:
        ValueError: lengths differ or an unknown label.
    """
    pred = np.asarray(pred_azimuth, dtype=np.float64).reshape(-1)
    labels = list(labels)
    if len(labels) != pred.size:
        raise ValueError(f"pred_azimuth and labels differ in length: {pred.size} vs {len(labels)}")
    k = np.array([viewpoint_index(x) for x in labels], dtype=np.int64)
    ok = np.isfinite(pred)
    j = np.full(pred.size, -1, dtype=np.int64)
    if ok.any():
        j[ok] = viewpoint_bin(pred[ok])
    n = int(pred.size)
    conf = np.zeros((8, 8), dtype=np.int64)
    np.add.at(conf, (k[ok], j[ok]), 1)
    hit = j == k
    miss = ~hit
    kinds = {
        "front_back": ok & miss & (j == front_back_mirror(k)),
        "left_right": ok & miss & (j == left_right_mirror(k)),
        "opposite": ok & miss & (j == np.mod(k + 4, 8)),
    }
    n_miss = int(miss.sum())
    out: dict[str, Any] = {
        "n": n,
        "n_failed": int((~ok).sum()),
        "accuracy": float(hit.mean()) if n else float("nan"),
        "per_view": {
            VIEWPOINTS[b]: {"n": int((k == b).sum()), "accuracy": float(hit[k == b].mean())}
            for b in range(8)
            if (k == b).any()
        },
        "views": list(VIEWPOINTS),
        "confusion": conf.tolist(),
        "predicted": {VIEWPOINTS[b]: int((j == b).sum()) for b in range(8)},
        "majority_accuracy": float(np.bincount(k, minlength=8).max() / n) if n else float("nan"),
        "chance": 1.0 / len(VIEWPOINTS),
    }
    for name, m in kinds.items():
        out[name] = float(m.sum() / n) if n else float("nan")
        out[f"{name}_of_misses"] = float(m.sum() / n_miss) if n_miss else 0.0
    return out


def coarse_markdown(m: dict[str, Any], title: str = "") -> str:
    """Markdown of :func:`coarse_viewpoint_metrics`: accuracy per labelled view, the confusion shares
    and the confusion matrix (rows: labelled view, columns: predicted view)."""
    lines = [title] if title else []
    views = [v for v in m["views"] if v in m["per_view"]]
    lines += ["| metric | " + " | ".join(views) + " | all |", "|---|" + "---|" * (len(views) + 1)]
    lines.append(
        "| 8-bin accuracy (%) | "
        + " | ".join(f"{100 * m['per_view'][v]['accuracy']:.1f}" for v in views)
        + f" | {100 * m['accuracy']:.1f} |"
    )
    lines.append("| images | " + " | ".join(str(m["per_view"][v]["n"]) for v in views) + f" | {m['n']} |")
    lines.append("")
    lines.append(
        f"Chance {100 * m['chance']:.1f}%; always the commonest label {100 * m['majority_accuracy']:.1f}%; "
        f"failed estimates {m['n_failed']} (counted wrong). Misses that are front/back confusions "
        f"{100 * m['front_back_of_misses']:.0f}%, left/right {100 * m['left_right_of_misses']:.0f}%, "
        f"opposite {100 * m['opposite_of_misses']:.0f}% (of all images: {100 * m['front_back']:.1f}%, "
        f"{100 * m['left_right']:.1f}%, {100 * m['opposite']:.1f}%)."
    )
    lines.append("")
    lines.append("Confusion (rows: labelled view, columns: predicted view):")
    lines.append("")
    lines.append("| label \\ predicted | " + " | ".join(m["views"]) + " |")
    lines.append("|---|" + "---|" * len(m["views"]))
    for b, v in enumerate(m["views"]):
        if v in m["per_view"]:
            lines.append(f"| {v} | " + " | ".join(str(c) for c in m["confusion"][b]) + " |")
    return "\n".join(lines) + "\n"
