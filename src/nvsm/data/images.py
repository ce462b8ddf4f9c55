"""The crops of a dataset as tensors: one dataset class for every method's training and inference.

:class:`PoseImages` serves NeMo's and NVSM's training and feature extraction (one category's split,
crops of one size) and the classification baselines (:meth:`PoseImages.from_items`: several
categories' splits at once, crops padded to the largest).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from nvsm.data.format import Annotation, DatasetError, Split
from nvsm.geometry import flip_poses, flip_principal

log = logging.getLogger(__name__)

__all__ = ["PoseImages", "cache_key"]


def cache_key(split: Split, record: Annotation) -> tuple[str, str]:
    """The key of a record's decoded crop in a :class:`PoseImages` ``cache``: ``(category, id)``."""
    return (split.category, record.id)


class PoseImages(torch.utils.data.Dataset):
    """Labelled crops as tensors.

    Items: ``(image (3, H, W) float in [0, 1], pose (4,), principal (2,), index)``. With ``flip``,
    each item is mirrored with probability 0.5 (one draw of ``numpy.random.default_rng(seed)`` per
    item read; in data-loader workers a generator per worker and epoch, see :meth:`_flip_rng`), its
    pose ``(2 pi - a, e, -theta)`` and its principal point too. Crops smaller than ``size`` are
    padded at the right and bottom with grey (0.5) before the flip; the principal
    point is in the padded crop's pixels. With ``labelled=False`` records without a pose (format
    label ``"viewpoint"`` or ``"none"``) are allowed and give a NaN pose (feature extraction only).
    With ``unreadable`` (a dict), an image that cannot be read (:class:`~nvsm.data.format.DatasetError`)
    is recorded there (id -> message) and served as a black crop instead of raising.

    Args:
        split: the split the records belong to.
        records: its records to serve (at least one).
        flip: random horizontal flips.
        seed: the flips' seed.
        cache: decoded crops ``{cache_key: (H, W, 3) uint8}``, shared by datasets over the same
            images so that each is decoded once (a private one when ``None``).
        size: ``(H, W)`` to pad every crop to; ``None``: the crops must all have one size.
        labelled: every record must carry a pose.
        unreadable: where to record unreadable images instead of raising.

    Raises:
        ValueError: no records, crops of several sizes without ``size``, or (``labelled``) a
            record without a pose.
    """

    def __init__(
        self,
        split: Split,
        records: Sequence[Annotation],
        flip: bool = False,
        seed: int = 0,
        cache: dict[tuple[str, str], np.ndarray] | None = None,
        size: tuple[int, int] | None = None,
        labelled: bool = True,
        unreadable: dict[str, str] | None = None,
    ):
        self._init([(split, r) for r in records], flip, seed, cache, size, split.root, labelled, unreadable)

    @classmethod
    def from_items(
        cls,
        items: Sequence[tuple[Split, Annotation]],
        flip: bool = False,
        seed: int = 0,
        cache: dict[tuple[str, str], np.ndarray] | None = None,
        size: tuple[int, int] | None = None,
        labelled: bool = True,
        unreadable: dict[str, str] | None = None,
    ) -> PoseImages:
        """The crops of ``(split, record)`` pairs from several splits (e.g. every category's), padded
        to ``size`` or, when ``None``, to the largest ``(H, W)`` among them.

        Raises:
            ValueError: no items, or (``labelled``) a record without a pose.
        """
        self = cls.__new__(cls)
        if not items:
            raise ValueError("no images selected")
        sizes = {(r.height, r.width) for _, r in items}
        self._init(items, flip, seed, cache, size or max(sizes), items[0][0].root, labelled, unreadable)
        return self

    def _init(self, items, flip, seed, cache, size, where, labelled, unreadable) -> None:
        self.items = list(items)
        self.unreadable = unreadable
        self.records = [r for _, r in self.items]
        self.flip = flip
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        self._rng_worker: int | None = None  # the data-loader worker seed self.rng was re-seeded for
        if not self.items:
            raise ValueError(f"{where}: no images selected")
        if labelled:
            no_pose = [r for r in self.records if not r.has_pose]
            if no_pose:
                raise ValueError(
                    f"{where}: {len(no_pose)} of {len(self.records)} records carry no pose (e.g. {no_pose[0].id}, "
                    f"label {no_pose[0].label!r}); training needs pose labels (an unlabelled pool goes to "
                    "nvsm train --unlabelled)"
                )
        sizes = {(r.height, r.width) for r in self.records}
        if size is None:
            if len(sizes) != 1:
                raise ValueError(
                    f"{where}: crops of different sizes {sorted(sizes)}; one size per category is expected"
                )
            size = next(iter(sizes))
        self.size: tuple[int, int] = tuple(size)
        self._cache: dict[tuple[str, str], np.ndarray] = {} if cache is None else cache

    def image(self, i: int) -> np.ndarray:
        """The decoded crop ``(H, W, 3)`` uint8 of item ``i`` (unpadded), cached in memory."""
        split, r = self.items[i]
        key = cache_key(split, r)
        if key not in self._cache:
            try:
                self._cache[key] = np.array(split.load_image(r), dtype=np.uint8)
            except DatasetError as exc:
                if self.unreadable is None:
                    raise
                log.error("%s (counted as a failed prediction)", exc)
                self.unreadable[r.id] = str(exc)
                return np.zeros((r.height, r.width, 3), dtype=np.uint8)
        return self._cache[key]

    def __len__(self) -> int:
        return len(self.items)

    def _flip_rng(self) -> np.random.Generator:
        """The flips' generator: ``self.rng`` in the main process; in a data-loader worker, re-seeded
        once from ``(seed, the worker's torch seed)`` (torch draws a new base seed for every epoch's
        workers), so workers and epochs do not repeat one another's flips (each worker holds a copy
        of the dataset, and the main process's generator never advances)."""
        info = torch.utils.data.get_worker_info()
        if info is not None and self._rng_worker != info.seed:
            self.rng = np.random.default_rng([self.seed, info.seed])
            self._rng_worker = info.seed
        return self.rng

    def __getitem__(self, i: int):
        r = self.records[i]
        img = torch.from_numpy(self.image(i)).permute(2, 0, 1).float() / 255.0
        h, w = self.size
        if img.shape[1:] != (h, w):
            img = F.pad(img, (0, w - img.shape[2], 0, h - img.shape[1]), value=0.5)
        pose = torch.tensor(r.pose if r.has_pose else [float("nan")] * 3 + [r.distance], dtype=torch.float32)
        principal = torch.tensor(r.principal, dtype=torch.float32)
        if self.flip and self._flip_rng().random() < 0.5:
            img = img.flip(-1)
            pose = flip_poses(pose[None])[0]
            principal = flip_principal(torch.tensor(r.principal, dtype=torch.float64), w).float()
        return img.contiguous(), pose, principal, i
