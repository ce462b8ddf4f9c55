"""The model's choices that configuration classes validate against (torch-free, like every module of
:mod:`nvsm.configs`): the neural meshes and the ImageNet trunk strides."""

from __future__ import annotations

from collections.abc import Sequence

__all__ = ["MESH_KINDS", "PRETRAINED_STRIDES", "check_strides"]

MESH_KINDS = ("cuboid", "car")
"""The neural meshes (:mod:`nvsm.mesh`): NeMo's ``"cuboid"``, or the ``"car"``-shaped one."""

PRETRAINED_STRIDES = (8, 16)
"""The trunk strides :meth:`nvsm.backbones.FeatureExtractor.pretrained_features` concatenates by default."""


def check_strides(strides: Sequence[int], name: str = "strides") -> tuple[int, ...]:
    """``strides`` as a tuple of ints after checking they are distinct values among 8, 16, 32.

    Raises:
        ValueError: empty, repeated, or another stride (the message names ``name``).
    """
    out = tuple(int(x) for x in strides)
    if not out or any(x not in (8, 16, 32) for x in out) or len(set(out)) != len(out):
        raise ValueError(f"{name}: distinct values among (8, 16, 32), got {out}")
    return out
