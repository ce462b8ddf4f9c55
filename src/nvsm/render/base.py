"""Fragments, differentiable barycentrics and feature interpolation, shared by all backends.

A rasteriser backend answers one question without gradients: *which face is visible at each
pixel centre* (a z-buffer over screen-space triangles). Everything differentiable is computed here,
in PyTorch, from that answer (the nvdiffrast idea): the barycentric coordinates of each pixel
centre inside its visible face are recomputed from the projected vertices, so gradients flow to the
pose (through the projection) and to the vertex features (through the interpolation). As with
PyTorch3D at ``blur_radius = 0, faces_per_pixel = 1``, there is no gradient from the silhouette
edges (which face wins a pixel is piecewise constant).

Conventions (see :mod:`nvsm.geometry`): screen coordinates ``uv = (u, v) = (column, row)`` in
pixels, pixel ``(r, c)`` has its centre at ``(c + 0.5, r + 0.5)``; ``depth > 0`` in front of the
camera. The visible surface is the one with the largest inverse depth, interpolated linearly in
screen space (what OpenGL's depth buffer does).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import torch

from nvsm.checks import check_finite, check_shape


class Rasterizer(Protocol):
    """A backend that finds the visible face per pixel."""

    name: str

    def face_index(
        self, uv: torch.Tensor, depth: torch.Tensor, faces: torch.Tensor, image_size: tuple[int, int]
    ) -> torch.Tensor:
        """Visible face per pixel.

        Args:
            uv: ``(B, V, 2)`` projected vertices in pixels.
            depth: ``(B, V)`` vertex depths (positive).
            faces: ``(F, 3)`` int64 vertex indices.
            image_size: ``(H, W)``.

        Returns:
            ``(B, H, W)`` int64 face index, ``-1`` where no face covers the pixel centre. No gradient.
        """
        ...


@dataclass
class Fragments:
    """The rasterised view of a batch.

    Attributes:
        face_idx: ``(B, H, W)`` int64 visible face per pixel, ``-1`` on the background.
        pix: ``(P,)`` int64 flat indices (into ``B * H * W``) of the covered pixels.
        pix_face: ``(P,)`` int64 visible face of each covered pixel.
        bary: ``(P, 3)`` barycentric coordinates of each covered pixel centre in its face
            (perspective-correct unless asked otherwise); differentiable w.r.t. the vertices.
        depth: ``(P,)`` depth of the surface at each covered pixel centre; differentiable.
    """

    face_idx: torch.Tensor
    pix: torch.Tensor
    pix_face: torch.Tensor
    bary: torch.Tensor
    depth: torch.Tensor

    @property
    def mask(self) -> torch.Tensor:
        """``(B, H, W)`` bool coverage mask."""
        return self.face_idx >= 0

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.face_idx.shape)  # type: ignore[return-value]

    def dense_bary(self) -> torch.Tensor:
        """``(B, H, W, 3)`` barycentrics, zero on the background."""
        b, h, w = self.shape
        out = self.bary.new_zeros(b * h * w, 3).index_put((self.pix,), self.bary)
        return out.reshape(b, h, w, 3)

    def dense_depth(self, background: float = float("inf")) -> torch.Tensor:
        """``(B, H, W)`` depth map, ``background`` where nothing is rendered."""
        b, h, w = self.shape
        out = self.depth.new_full((b * h * w,), background).index_put((self.pix,), self.depth)
        return out.reshape(b, h, w)


def check_mesh_inputs(uv: torch.Tensor, depth: torch.Tensor, faces: torch.Tensor) -> tuple[int, int, int]:
    """Validate rasteriser inputs; return ``(B, V, F)``."""
    dims = check_shape(uv, ["B", "V", 2], "uv")
    check_shape(depth, [dims["B"], dims["V"]], "depth")
    f = check_shape(faces, ["F", 3], "faces")["F"]
    if f == 0:
        raise ValueError("faces: the mesh has no faces")
    if faces.dtype not in (torch.int64, torch.int32):
        raise TypeError(f"faces: expected an integer tensor, got {faces.dtype}")
    if faces.min() < 0 or faces.max() >= dims["V"]:
        raise ValueError(f"faces: vertex indices must lie in [0, {dims['V']}), got [{faces.min()}, {faces.max()}]")
    check_finite(uv, "uv")
    if (depth <= 0).any():
        raise ValueError("depth: vertices at or behind the camera (depth <= 0)")
    return dims["B"], dims["V"], f


def barycentrics(
    uv: torch.Tensor,
    depth: torch.Tensor,
    faces: torch.Tensor,
    face_idx: torch.Tensor,
    perspective_correct: bool = True,
) -> Fragments:
    """Differentiable barycentrics of every covered pixel centre in its visible face.

    Args:
        uv: ``(B, V, 2)`` projected vertices (pixels), may require grad.
        depth: ``(B, V)`` vertex depths, may require grad.
        faces: ``(F, 3)`` int64.
        face_idx: ``(B, H, W)`` visible face per pixel (``-1`` = none), from a backend.
        perspective_correct: interpolate in 3D (``True``) or in screen space (``False``, PyTorch3D
            0.2's default used by NeMo).

    Returns:
        :class:`Fragments`.
    """
    b, h, w = face_idx.shape
    flat = face_idx.reshape(-1)
    pix = torch.nonzero(flat >= 0).squeeze(1)
    f = flat[pix]
    bi = torch.div(pix, h * w, rounding_mode="floor")
    rem = pix - bi * (h * w)
    row = torch.div(rem, w, rounding_mode="floor")
    col = rem - row * w
    vid = faces[f]  # (P, 3)
    q = uv[bi[:, None], vid]  # (P, 3, 2)
    p = torch.stack([col, row], dim=-1).to(uv.dtype) + 0.5  # (P, 2)
    q0, q1, q2 = q[:, 0], q[:, 1], q[:, 2]

    def cross(a: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        return a[:, 0] * c[:, 1] - a[:, 1] * c[:, 0]

    area = cross(q1 - q0, q2 - q0)
    area = torch.where(area.abs() < 1e-20, torch.full_like(area, 1e-20), area)
    l0 = cross(q1 - p, q2 - p) / area
    l1 = cross(q2 - p, q0 - p) / area
    l2 = 1.0 - l0 - l1
    lam = torch.stack([l0, l1, l2], dim=-1)
    z = depth[bi[:, None], vid]  # (P, 3)
    inv = (lam / z).sum(-1)  # screen-linear inverse depth
    if perspective_correct:
        lam = (lam / z) / inv[:, None]
    return Fragments(face_idx=face_idx, pix=pix, pix_face=f, bary=lam, depth=1.0 / inv)


def interpolate_features(fragments: Fragments, faces: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
    """Barycentric interpolation of vertex features over the visible faces (the "shader").

    Args:
        fragments: from :func:`barycentrics`.
        faces: ``(F, 3)`` int64.
        features: ``(V, D)`` shared by the batch or ``(B, V, D)`` per image.

    Returns:
        ``(B, H, W, D)`` feature map, zero on the background (channels last, as PyTorch3D's images;
        use ``.permute(0, 3, 1, 2)`` to compare with ``(B, D, H, W)`` backbone maps).
    """
    b, h, w = fragments.shape
    vid = faces[fragments.pix_face]  # (P, 3)
    lam = fragments.bary.to(features.dtype)
    if features.dim() == 2:
        corner = features[vid]  # (P, 3, D)
    else:
        bi = torch.div(fragments.pix, h * w, rounding_mode="floor")
        corner = features[bi[:, None], vid]
    vals = torch.einsum("pk,pkd->pd", lam, corner)
    d = features.shape[-1]
    # gather into the dense map (row 0 = background) rather than zero-fill + scatter: one write pass
    lookup = torch.zeros(b * h * w, dtype=torch.long, device=vals.device)
    lookup[fragments.pix] = torch.arange(1, vals.shape[0] + 1, device=vals.device)
    out = torch.cat([vals.new_zeros(1, d), vals]).index_select(0, lookup)
    return out.reshape(b, h, w, d)
