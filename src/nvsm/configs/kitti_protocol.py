"""The paper's KITTI protocol (:mod:`nvsm.kitti_protocol`): its methods and budgets (torch-free, as
every module of :mod:`nvsm.configs`). Its profiles are experiments of the one registry
(:mod:`nvsm.experiments.kitti`); the names are also importable from :mod:`nvsm.kitti_protocol`.
"""

from __future__ import annotations

__all__ = ["METHODS", "PROFILE_NAMES", "SHOTS"]

METHODS = ("nemo", "nvsm")
"""The methods the protocol trains and compares."""
SHOTS = (7, 20, 50)
"""The paper's KITTI budgets."""
PROFILE_NAMES = ("default", "quick", "short")
"""The names of :data:`nvsm.experiments.kitti.PROFILES` (``nvsm kitti-protocol --profile``'s choices
without importing the experiments; a test checks that the two agree)."""
