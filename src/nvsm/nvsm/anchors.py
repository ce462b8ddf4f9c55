"""Mesh features from the labelled images (paper eqs. 1 and 7): project the cuboid's vertices with
each labelled image's pose, keep the visible ones (z-buffer), sample the image's unit feature map
there and average over the anchors. A vertex that no anchor sees gets a zero feature (no evidence)
and is never drawn. Also the labelled views themselves (:func:`anchor_views`: the anchors and their
mirrored copies)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F

from nvsm.checks import check_shape
from nvsm.data.format import Annotation
from nvsm.geometry import Camera, flip_poses, flip_principal, pose_to_rotation, project_points, rotation_error
from nvsm.memory import sample_features
from nvsm.mesh import CuboidMesh, vertex_visibility


@torch.no_grad()
def anchor_mesh_features(
    fmaps: torch.Tensor,
    poses: torch.Tensor,
    principal: torch.Tensor,
    mesh: CuboidMesh,
    crop_camera: Camera,
    stride: int = 8,
    backend: str = "auto",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mesh features from labelled images (paper eqs. 1 and 7).

    Args:
        fmaps: ``(A, C, h, w)`` unit feature maps of the anchors (stride ``stride``).
        poses: ``(A, 4)`` their poses (radians, :mod:`nvsm.geometry` convention).
        principal: ``(A, 2)`` their principal points in crop pixels.
        mesh: the cuboid.
        crop_camera: the crop camera (its principal point is replaced by ``principal``).

    Returns:
        ``(sigma (V, C), seen (V,) long)``: the unit mean feature of each vertex over the anchors
        where it is visible (zero rows where no anchor sees it) and the number of those anchors.
    """
    return mesh_features_from_sums(
        *anchor_feature_sums(fmaps, poses, principal, mesh, crop_camera, stride=stride, backend=backend)
    )


@torch.no_grad()
def anchor_feature_sums(
    fmaps: torch.Tensor,
    poses: torch.Tensor,
    principal: torch.Tensor,
    mesh: CuboidMesh,
    crop_camera: Camera,
    stride: int = 8,
    backend: str = "auto",
) -> tuple[torch.Tensor, torch.Tensor]:
    """The sums behind eq. 7: ``(s (V, C) float32, n (V,) long)``, the sum of each vertex's unit
    features over the anchors where it is visible and the number of those anchors (arguments as
    :func:`anchor_mesh_features`). Sums over disjoint sets of anchors add up (ranks of a
    data-parallel run each sum their share; :func:`mesh_features_from_sums` normalises the total)."""
    a = check_shape(fmaps, ["A", "C", "h", "w"], "fmaps")["A"]
    check_shape(poses, [a, 4], "poses")
    check_shape(principal, [a, 2], "principal")
    cam = Camera(crop_camera.focal, crop_camera.image_size, principal.double())
    uv, _ = project_points(mesh.vertices, poses.double(), cam)
    vis = vertex_visibility(mesh, poses.double(), cam, backend=backend)
    f = sample_features(fmaps.float(), uv.float(), stride)  # (A, V, C)
    w = vis.float()[..., None]
    return (f * w).sum(0), vis.sum(0)


def mesh_features_from_sums(s: torch.Tensor, n: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. 7 from :func:`anchor_feature_sums`' ``s (V, C)`` and ``n (V,)``: ``(sigma (V, C), n)``,
    the unit mean where ``n > 0`` and zero rows elsewhere."""
    check_shape(n, [s.shape[0]], "n")
    return torch.where((n > 0)[:, None], F.normalize(s, dim=1), torch.zeros_like(s)), n


def anchor_views(anchors: Sequence[Annotation], flip: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """``(poses (A', 4), principal (A', 2))`` of the labelled views, float64: the anchors' own, then
    (with ``flip``) their mirrored copies (:func:`nvsm.geometry.flip_poses`), ``A' = 2 A``."""
    poses = torch.tensor([r.pose for r in anchors], dtype=torch.float64)
    principal = torch.tensor([r.principal for r in anchors], dtype=torch.float64)
    if flip:
        w = torch.tensor([float(r.width) for r in anchors], dtype=torch.float64)
        poses = torch.cat([poses, flip_poses(poses)])
        principal = torch.cat([principal, flip_principal(principal, w)])
    return poses, principal


def max_spread_deg(poses: torch.Tensor) -> float:
    """The largest rotation between two of ``poses (A, 4)``, degrees (0 for fewer than two)."""
    if poses.shape[0] < 2:
        return 0.0
    rot = pose_to_rotation(poses.double())
    return math.degrees(float(rotation_error(rot[:, None], rot[None, :]).max()))
