r"""Pose geometry: PASCAL3D+ viewpoints, cameras, projection, crop normalisation and pose metrics.

All conventions of the package are written down here, once. The package holds them by concept:
:mod:`~nvsm.geometry.poses` (poses, rotations, flips), :mod:`~nvsm.geometry.camera` (the camera,
projection, feature grids), :mod:`~nvsm.geometry.frames` (a photo's camera frame and a crop's virtual
camera), :mod:`~nvsm.geometry.crop` (crop normalisation) and :mod:`~nvsm.geometry.metrics` (rotation
error, pose metrics); every name is importable from ``nvsm.geometry`` itself.

**World (object) frame.** PASCAL3D+'s CAD frame: ``z`` up, the object's front facing ``-y``
(a camera at azimuth 0 sits on the ``-y`` axis and sees the front), ``x`` the lateral axis.

**Pose.** A pose is a tensor ``(..., 4)`` with columns ``(azimuth, elevation, theta, distance)``
(:data:`POSE_FIELDS`), angles in **radians**:

* azimuth ``a``: rotation of the camera about the world ``+z`` axis; ``a = 0`` puts the camera on
  ``-y``; range ``[0, 2*pi)``.
* elevation ``e``: ``e > 0`` puts the camera above the object.
* theta ``t``: in-plane rotation, counter-clockwise on screen.
* distance ``d``: distance of the camera centre from the world origin (the camera always looks at
  the origin, as in PASCAL3D+).

**Camera centre and rotation** (PASCAL3D+'s ``project_3d.m``)::

    C = d * (cos e * sin a, -cos e * cos a, sin e)
    R = Rz(t) @ Rx(e - pi/2) @ Rz(-a)          (world -> camera)
    X_cam = R @ (X - C)

The camera looks along ``-z_cam``, with ``x_cam`` to the right and ``y_cam`` up; the depth of a
point is ``-Z_cam`` (positive in front of the camera).

**Pixels.** ``uv = (u, v) = (column, row)``, continuous coordinates in which pixel ``(row, col)``
covers ``[col, col + 1) x [row, row + 1)``; its centre is ``(col + 0.5, row + 0.5)``. A
:class:`Camera` holds the focal length in pixels (PASCAL3D+'s ``focal * viewport``), the principal
point ``(px, py)`` and the image size ``(H, W)``::

    u = px + f * X_cam / (-Z_cam)
    v = py - f * Y_cam / (-Z_cam)

This is exactly PASCAL3D+'s projection (which applies the in-plane rotation after the perspective
division; the two orders agree because ``Rz`` does not change depth).

**Feature grids.** A feature map of stride ``s`` has cell ``(i, j)`` covering image pixels
``[s*j, s*(j+1)) x [s*i, s*(i+1))``: grid coordinates are image coordinates divided by ``s``
(:meth:`Camera.for_stride`), and the cell holding a point is ``floor(uv / s)``.

**Crop normalisation** (NeMo): every training or test crop is rescaled so that the object looks as
if it were at distance 5 seen with focal 3000 px, and centred on the principal point (the projection
of the object origin) -- see :func:`normalise_crop`.

**Photos and their camera frame.** A crop is centred on the object: its camera is a *virtual*
camera that shares the photo camera's centre and is turned by the smallest rotation ``W`` taking the
ray through the object centre onto the optical axis. A pose (azimuth, elevation, theta) read from a
crop is therefore the PASCAL3D+ viewpoint **relative to that ray**; the object's rotation in the
photo's own camera frame (PASCAL3D+ camera axes: ``x`` right, ``y`` up, looking along ``-z``) is
``R_cam = W^T camera_rotation(a, e, t)`` -- :func:`viewpoint_to_camera_rotation` and its inverse
:func:`camera_rotation_to_viewpoint` (used by the KITTI converter and by :mod:`nvsm.api`). OpenCV's
and KITTI's camera axes (``y`` down, ``z`` forward) are ``CV_FROM_PASCAL_CAMERA @`` these.

**Rotation error**: ``Delta(R1, R2) = ||logm(R1^T R2)||_F / sqrt(2)``, the geodesic angle, computed
as ``arccos((tr(R1^T R2) - 1) / 2)`` through ``atan2`` (exact near 0 and pi) -- see
:func:`rotation_error`.
"""

from __future__ import annotations

from nvsm.geometry.camera import (
    CANONICAL_FOCAL,
    MIN_DEPTH,
    Camera,
    feature_cells,
    project_camera_points,
    project_points,
    to_feature_grid,
    transform_points,
)
from nvsm.geometry.crop import CropInfo, normalisation_scale, normalise_crop
from nvsm.geometry.frames import (
    CV_FROM_PASCAL_CAMERA,
    camera_rotation_to_viewpoint,
    pixel_ray,
    ray_rotation,
    viewpoint_to_camera_rotation,
)
from nvsm.geometry.metrics import PoseMetrics, pose_error, pose_metrics, rotation_error
from nvsm.geometry.poses import (
    CANONICAL_DISTANCE,
    POSE_FIELDS,
    camera_center,
    camera_center_to_angles,
    camera_rotation,
    check_poses,
    flip_poses,
    flip_principal,
    make_poses,
    pose_to_extrinsics,
    pose_to_rotation,
    rot_x,
    rot_z,
    rotation_to_angles,
    wrap_angle,
)

__all__ = [
    "CANONICAL_DISTANCE",
    "CANONICAL_FOCAL",
    "CV_FROM_PASCAL_CAMERA",
    "Camera",
    "CropInfo",
    "MIN_DEPTH",
    "POSE_FIELDS",
    "PoseMetrics",
    "camera_center",
    "camera_center_to_angles",
    "camera_rotation",
    "camera_rotation_to_viewpoint",
    "check_poses",
    "feature_cells",
    "flip_poses",
    "flip_principal",
    "make_poses",
    "normalisation_scale",
    "normalise_crop",
    "pixel_ray",
    "pose_error",
    "pose_metrics",
    "pose_to_extrinsics",
    "pose_to_rotation",
    "project_camera_points",
    "project_points",
    "ray_rotation",
    "rot_x",
    "rot_z",
    "rotation_error",
    "rotation_to_angles",
    "to_feature_grid",
    "transform_points",
    "viewpoint_to_camera_rotation",
    "wrap_angle",
]
