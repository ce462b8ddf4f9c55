"""The E-step's steps over the ranks of a data-parallel run (``torchrun``; :mod:`nvsm.dist`).

Each rank extracts and sums eq. 7's features over its contiguous share of the anchors (sums and
counts all-reduced), scores every synthesized view against its share of the unlabelled pool (the
``(S, M)`` scores gathered in rank order) and refines the pseudo-labels of its share (gathered in
order), so every rank selects and holds one process's pseudo-labels. In one process every collective
returns its input and each function is its one-process counterpart, bit for bit."""

from __future__ import annotations

import torch

from nvsm import dist
from nvsm.checks import check_shape
from nvsm.geometry import Camera
from nvsm.mesh import CuboidMesh
from nvsm.nvsm.anchors import anchor_feature_sums, mesh_features_from_sums
from nvsm.nvsm.matching import score_poses


def rank_subset(data: torch.utils.data.Dataset, share: range) -> torch.utils.data.Dataset:
    """The items ``share`` of ``data`` (``data`` itself when the share is all of it: one process)."""
    if share == range(len(data)):  # type: ignore[arg-type]
        return data
    return torch.utils.data.Subset(data, list(share))


@torch.no_grad()
def anchor_mesh_features_ranks(
    features,
    data: torch.utils.data.Dataset,
    poses: torch.Tensor,
    principal: torch.Tensor,
    mesh: CuboidMesh,
    crop_camera: Camera,
    stride: int = 8,
    flip: bool = False,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. 7 over the ranks: each rank extracts the features of its contiguous share
    (:func:`nvsm.dist.shard`) of the ``A`` anchors (and of their mirrored copies with ``flip``),
    sums them (:func:`~nvsm.nvsm.anchors.anchor_feature_sums`), and the sums and counts are summed over the ranks
    (:func:`nvsm.dist.all_reduce_sum`), so every rank holds the same mesh features. In one process
    this is :func:`~nvsm.nvsm.anchors.anchor_mesh_features` on all the anchors, bit for bit.

    Args:
        features: ``features(dataset, flip) -> (N, C, h, w)`` unit feature maps of a dataset's images.
        data: the ``A`` anchors' images.
        poses: ``(A', 4)`` the labelled views (:func:`~nvsm.nvsm.anchors.anchor_views` order: the anchors, then with
            ``flip`` their mirrored copies, ``A' = 2 A``).
        principal: ``(A', 2)`` their principal points.
        flip: whether ``poses`` holds the mirrored copies.

    Returns:
        ``(sigma (V, C), seen (V,) long)`` as :func:`~nvsm.nvsm.anchors.anchor_mesh_features`.
    """
    a = len(data)  # type: ignore[arg-type]
    check_shape(poses, [2 * a if flip else a, 4], "poses")
    share = dist.shard(a)
    views = list(share) + ([a + i for i in share] if flip else [])
    sums: tuple[torch.Tensor, torch.Tensor] | None = None
    if views:
        sub = rank_subset(data, share)
        fa = features(sub, False)
        if flip:
            fa = torch.cat([fa, features(sub, True)])
        sums = anchor_feature_sums(fa, poses[views], principal[views], mesh, crop_camera, stride)
    if dist.is_distributed():
        shapes = [x for x in dist.all_gather_objects(None if sums is None else tuple(sums[0].shape)) if x]
        s, n = sums or (torch.zeros(shapes[0]), torch.zeros(shapes[0][0], dtype=torch.long))
        sums = dist.all_reduce_sum(s), dist.all_reduce_sum(n)
    if sums is None:
        raise ValueError("anchor_mesh_features_ranks: no anchors")
    return mesh_features_from_sums(*sums)


@torch.no_grad()
def pool_match_scores(
    vertices: torch.Tensor,
    faces: torch.Tensor,
    sigma: torch.Tensor,
    poses: torch.Tensor,
    grid_camera: Camera,
    fmaps: torch.Tensor,
    n_pool: int,
    region: str = "object",
) -> torch.Tensor:
    """Eq. 3 over the ranks: :func:`~nvsm.nvsm.matching.score_poses` of the ``S`` views against this rank's contiguous
    share ``fmaps (M_r, C, h, w)`` of the unlabelled pool (:func:`nvsm.dist.shard` of ``n_pool``; an
    empty share may be ``(0,)``), gathered along the pool axis in rank order, so every rank holds
    the ``(S, n_pool)`` scores of one process (column for column the same computation).

    Raises:
        ValueError: the shares do not add up to ``n_pool``.
    """
    share = dist.shard(n_pool)
    if fmaps.shape[0] != len(share):
        raise ValueError(f"fmaps: this rank's share of the pool has {len(share)} images, got {fmaps.shape[0]} maps")
    if len(share):
        local = score_poses(vertices, faces, sigma, poses, grid_camera, fmaps, region=region)
    else:
        local = torch.zeros(poses.shape[0], 0, device=vertices.device)
    scores = dist.all_gather_cat(local, dim=1)
    check_shape(scores, [poses.shape[0], n_pool], "gathered scores")
    return scores


def refine_owned(index: torch.Tensor, poses: torch.Tensor, fmaps: torch.Tensor, n_pool: int, refine) -> torch.Tensor:
    """Refine pseudo-labels over the ranks: each rank refines those whose pool image lies in its
    share (:func:`nvsm.dist.shard` of ``n_pool``, whose feature maps ``fmaps (M_r, C, h, w)`` it
    holds), and the refined poses are gathered in rank order, which is the order of ``index``
    (sorted) since the shares are contiguous.

    Args:
        index: ``(N,)`` sorted pool indices of the pseudo-labels (the same on every rank).
        poses: ``(N, 4)`` their poses.
        fmaps: this rank's share of the pool's feature maps.
        refine: ``refine(poses (K, 4), fmaps (K, C, h, w)) -> (K, 4)``.

    Returns:
        ``(N, 4)`` refined poses, the same on every rank.

    Raises:
        ValueError: ``index`` unsorted or outside ``[0, n_pool)``, or ``poses`` not ``(N, 4)``.
    """
    n = check_shape(index, ["N"], "index")["N"]
    check_shape(poses, [n, 4], "poses")
    if n and (int(index.min()) < 0 or int(index.max()) >= n_pool or bool((index.diff() < 0).any())):
        raise ValueError(f"index: pseudo-labels' pool indices must be sorted and lie in [0, {n_pool})")
    share = dist.shard(n_pool)
    mine = (index >= share.start) & (index < share.stop)
    local = poses[mine]
    if local.shape[0]:
        local = refine(local, fmaps[index[mine] - share.start])
    out = dist.all_gather_cat(local)
    check_shape(out, [index.shape[0], 4], "gathered poses")
    return out
