"""Few-shot label splits: which images of a dataset split count as labelled.

A few-shot split is a JSON file ``<dataset>/<SPLITS_DIR>/<category>_<split>_shots<N>_seed<S>.json``
(:data:`nvsm.data.format.SPLITS_DIR`, outside the dataset's content hash) holding::

    {"category": "car", "split": "train", "shots": 7, "seed": 0, "method": "fps",
     "pool_size": 312, "ids": [...sorted record ids...]}

Selection (:func:`fewshot_split`):

* ``fps`` (the default for ``shots <= 7``, the field's smallest budget): farthest-point sampling
  in rotation space, so that the few labelled images spread over the viewpoints. The first image is
  drawn by the seeded RNG; each next one maximises its geodesic rotation distance
  (:func:`nvsm.geometry.rotation_error` between the records' rotations
  :func:`nvsm.geometry.pose_to_rotation`) to the images already chosen (ties: the smallest id).
* ``random`` (the default for larger budgets): a seeded uniform sample without replacement.

Both are deterministic given the records and the seed (records are taken in id order, so the
result does not depend on the order of the annotation file).
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch

from nvsm.data.format import SPLITS_DIR, Annotation, DatasetError, Split
from nvsm.geometry import pose_to_rotation, rotation_error
from nvsm.io import json_text

log = logging.getLogger(__name__)

FPS_MAX_SHOTS = 7
"""``method="auto"`` uses farthest-point sampling up to this many shots, random sampling above."""

METHODS = ("auto", "fps", "random")

_KEYS = ("category", "split", "shots", "seed", "method", "ids")


def _farthest_points(rot: torch.Tensor, shots: int, rng: np.random.Generator) -> list[int]:
    """Indices of ``shots`` rotations ``(N, 3, 3)`` chosen by farthest-point sampling."""
    n = rot.shape[0]
    first = int(rng.integers(n))
    chosen = [first]
    dist = rotation_error(rot, rot[first].expand_as(rot))  # (N,) distance to the chosen set
    for _ in range(shots - 1):
        d = dist.clone()
        d[chosen] = -1.0  # never pick twice (duplicate poses have distance 0, not -1)
        nxt = int(torch.argmax(d))  # first maximum: the smallest index, i.e. the smallest id
        chosen.append(nxt)
        dist = torch.minimum(dist, rotation_error(rot, rot[nxt].expand_as(rot)))
    return chosen


def fewshot_split(split: Split, shots: int, seed: int, method: str = "auto") -> dict[str, Any]:
    """Choose the labelled images of a split.

    Args:
        split: the records to choose from (:meth:`nvsm.data.format.Dataset.split`).
        shots: how many images to label (``1 <= shots <= len(split)``).
        seed: seed of the RNG (the first FPS point, or the random sample).
        method: ``"auto"`` (FPS for ``shots <= 7``, else random), ``"fps"`` or ``"random"``.

    Returns:
        ``{"category", "split", "shots", "seed", "method", "pool_size", "ids"}`` with ``ids`` sorted
        and ``method`` the one used (``"fps"`` or ``"random"``).

    Raises:
        ValueError: ``shots < 1``, more shots than records, or an unknown method.
    """
    if method not in METHODS:
        raise ValueError(f"method: must be one of {METHODS}, got {method!r}")
    if isinstance(shots, bool) or int(shots) != shots:
        raise ValueError(f"shots: must be an integer, got {shots!r}")
    shots = int(shots)
    pool = sorted(split.records, key=lambda r: r.id)
    where = f"{split.category}/{split.name}"
    if shots < 1:
        raise ValueError(f"shots: must be at least 1, got {shots}")
    if shots > len(pool):
        raise ValueError(f"shots: {shots} requested but {where} has only {len(pool)} images")
    used = method if method != "auto" else ("fps" if shots <= FPS_MAX_SHOTS else "random")
    rng = np.random.default_rng(seed)
    if used == "fps":
        angles = torch.tensor([[r.azimuth, r.elevation, r.theta] for r in pool], dtype=torch.float64)
        idx = _farthest_points(pose_to_rotation(angles), shots, rng)
    else:
        idx = rng.choice(len(pool), size=shots, replace=False).tolist()
    ids = sorted(pool[i].id for i in idx)
    log.debug("%s: %d-shot %s split (seed %d) from %d images", where, shots, used, seed, len(pool))
    return {
        "category": split.category,
        "split": split.name,
        "shots": shots,
        "seed": int(seed),
        "method": used,
        "pool_size": len(pool),
        "ids": ids,
    }


def split_path(dataset_root: str | Path, category: str, split: str, shots: int, seed: int) -> Path:
    """Where :func:`save_split` writes a split: ``<root>/<SPLITS_DIR>/<cat>_<split>_shots<N>_seed<S>.json``."""
    return Path(dataset_root) / SPLITS_DIR / f"{category}_{split}_shots{int(shots)}_seed{int(seed)}.json"


def _check_info(info: Any, where: str) -> dict[str, Any]:
    if not isinstance(info, dict):
        raise DatasetError(f"{where}: a split must be a JSON object, got {type(info).__name__}")
    missing = [k for k in _KEYS if k not in info]
    if missing:
        raise DatasetError(f"{where}: split lacks {missing}")
    ids = info["ids"]
    if not isinstance(ids, list) or not all(isinstance(i, str) for i in ids):
        raise DatasetError(f"{where}: 'ids' must be a list of strings")
    if len(ids) != info["shots"] or len(set(ids)) != len(ids):
        raise DatasetError(
            f"{where}: 'ids' must hold {info['shots']} distinct ids, got {len(ids)} ({len(set(ids))} distinct)"
        )
    return info


def save_split(dataset_root: str | Path, info: dict[str, Any]) -> Path:
    """Write a split (from :func:`fewshot_split`) into the dataset, atomically.

    Raises:
        DatasetError: ``dataset_root`` is not a dataset folder, or ``info`` is malformed.
    """
    root = Path(dataset_root)
    if not (root / "dataset.json").is_file():
        raise DatasetError(f"{root / 'dataset.json'}: not found; is {root} an nvsm dataset?")
    _check_info(info, "split")
    path = split_path(root, info["category"], info["split"], info["shots"], info["seed"])
    path.parent.mkdir(exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(json_text({**info, "ids": sorted(info["ids"])}, indent=2, sort_keys=True) + "\n")
    tmp.replace(path)
    log.info("wrote few-shot split %s", path)
    return path


def load_split(path: str | Path) -> dict[str, Any]:
    """Read a split file written by :func:`save_split`.

    Raises:
        DatasetError: a missing file, not JSON, or missing fields (naming the file).
    """
    path = Path(path)
    try:
        info = json.loads(path.read_text())
    except FileNotFoundError:
        raise DatasetError(f"{path}: split file not found") from None
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{path}: not JSON ({exc})") from exc
    return _check_info(info, str(path))


def select_records(split: Split, shots: int | None, seed: int) -> list[Annotation]:
    """All records of ``split`` (``shots=None``), or its few-shot labelled subset of ``shots`` images
    drawn with ``seed`` (:func:`fewshot_split`), in the split's order."""
    if shots is None:
        return list(split.records)
    ids = set(fewshot_split(split, shots, seed)["ids"])
    return [r for r in split.records if r.id in ids]
