"""The render-and-compare schedule (:class:`PoseConfig`; torch-free, as every module of
:mod:`nvsm.configs`): typed settings (:func:`nvsm.settings.setting`), validated when built, whose
help texts and defaults ``nvsm eval`` and ``nvsm predict`` turn into their options
(:func:`nvsm.settings.add_override_arguments`).

:class:`PoseConfig` is also importable as :class:`nvsm.pose.PoseConfig`, where the estimator runs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from nvsm.settings import setting, validate

__all__ = ["BACKENDS", "INIT_SCORES", "PoseConfig"]

BACKENDS = ("auto", "torch", "gl")
"""The rasteriser backends (:attr:`PoseConfig.backend`, :func:`nvsm.render.get_rasterizer`)."""

INIT_SCORES = ("auto", "loss", "object")
"""How the initial grid poses are ranked (:attr:`PoseConfig.init_score`)."""


@dataclass
class PoseConfig:
    """The render-and-compare schedule (:class:`nvsm.pose.PoseEstimator`), validated when built
    (:func:`nvsm.settings.validate`: a wrong type, range or choice raises naming the field).

    Attributes:
        azimuths: number of initial azimuths, evenly spaced over ``[0, 2 pi)``.
        elevations_deg: initial elevations.
        thetas_deg: initial in-plane rotations.
        steps: Adam refinement steps (NeMo: 300).
        lr: Adam learning rate (NeMo: 0.05), decayed by ``decay`` at each fraction in ``milestones``.
        betas: Adam betas (NeMo: 0.4, 0.6).
        distance: initial distance (crops are normalised to 5).
        use_clutter: use the clutter vector in the loss (NeMo's default).
        batch_size: images refined together.
        backend: rasteriser backend.
    """

    azimuths: int = setting(12, "initial azimuths, evenly spaced over [0, 2 pi)", section="pose", low=1)
    elevations_deg: tuple[float, ...] = setting(
        (-30.0, 0.0, 30.0, 60.0), "initial elevations, degrees", section="pose", low=-90, high=90
    )
    thetas_deg: tuple[float, ...] = setting((-30.0, 0.0, 30.0), "initial in-plane rotations, degrees", section="pose")
    steps: int = setting(
        30,
        "refinement steps of the default schedule (default: {default}; 0: the best initial pose)",
        section="pose",
        low=0,
    )
    lr: float = setting(0.05, "Adam learning rate of the refinement", section="pose", low=0, low_open=True)
    betas: tuple[float, float] = setting((0.4, 0.6), "Adam betas of the refinement", section="pose", low=0, high=1)
    milestones: tuple[float, ...] = setting(
        (1 / 3, 2 / 3), "fractions of the steps at which lr decays", section="pose", low=0, high=1
    )
    decay: float = setting(0.2, "factor of lr at each milestone", section="pose", low=0, low_open=True)
    distance: float = setting(5.0, "initial distance (crops are normalised to 5)", section="pose", low=0, low_open=True)
    use_clutter: bool = setting(True, "use the clutter vector in the loss (NeMo's default)", section="pose")
    batch_size: int = setting(16, "images refined together", section="pose", low=1)
    backend: str = setting(
        "auto",
        "rasteriser: auto (gl on the CPU where its EGL context opens, else torch), torch or gl",
        section="pose",
        choices=BACKENDS,
    )
    starts: int = setting(1, "grid poses refined per image (default {default}, as NeMo)", section="pose", low=1)
    """Refine this many grid poses per image (the best, then the next best at least
    ``start_separation_deg`` away in rotation) and keep the lowest final loss. NeMo refines one."""
    start_separation_deg: float = setting(60.0, "least rotation between two starts, degrees", section="pose", low=0)
    init_score: str = setting("auto", "how the initial grid poses are ranked", section="pose", choices=INIT_SCORES)
    """How the initial grid poses are ranked: ``"loss"`` (NeMo's clutter-robust loss of the
    :mod:`nvsm.pose` docstring), ``"object"`` (the mean cosine similarity over the cells the pose's
    cuboid covers, rendered features normalised per cell: NVSM's eq. 3 with ``region="object"``), or
    ``"auto"``: ``"object"`` for models on ImageNet features
    (:attr:`nvsm.model.ModelConfig.feature_source`, whose non-negative cosines make NeMo's loss favour
    poses that cover more cells), ``"loss"`` otherwise. Refinement always uses NeMo's loss."""
    flip_test: bool = setting(
        False,
        "score the initial grid on each crop and on its mirror at the mirrored poses (PoseConfig.flip_test)",
        section="pose",
    )
    """Test-time mirroring of the grid: each grid pose ``p`` is scored on the image and, at the mirrored
    pose :func:`nvsm.geometry.flip_poses` ``(2 pi - a, e, -theta)``, on the horizontally mirrored image
    (an ``x``-symmetric object's mirror image shows it at the mirrored pose), and the two losses are
    averaged before the best starts are chosen; refinement then runs on the image alone. Callers pass
    the mirrored image's features (:meth:`nvsm.pose.PoseEstimator.__call__`'s ``mirrored``); costs one
    more feature pass and grid scoring per image."""
    threads: int | None = setting(
        1, "CPU threads of the scoring and refinement (none: torch's setting)", section="pose", low=1
    )
    """CPU intra-op threads of the scoring and refinement (:func:`nvsm.threads.cpu_threads`: many small
    operations, which more threads only slow down, most on a shared machine); ``None``: torch's setting."""

    frontback: bool = setting(
        False,
        "after render-and-compare, refine each pose's twin turned 180 degrees in azimuth and keep the "
        "lower loss (PoseConfig.frontback, nvsm.frontback)",
        section="pose",
        flag="--front-back",
    )
    """After refinement, compare each prediction with its twin turned by pi in azimuth, both refined,
    and keep the lower loss (:mod:`nvsm.frontback`; not in the paper). Costs one more refinement per
    candidate."""
    frontback_diagonal: bool = setting(
        False,
        "--front-back with the front/back and left/right mirrored poses as candidates too",
        section="pose",
        flag="--front-back-diagonal",
    )
    """With ``frontback``: also the front/back and left/right mirrored poses as candidates."""
    frontback_steps: int | None = setting(
        None, "Adam steps per front/back candidate (none: steps)", section="pose", low=0
    )
    """Adam steps per front/back candidate (``None``: ``steps``)."""

    def __post_init__(self) -> None:
        validate(self)  # every field's type, range and choices, naming the field (nvsm.settings)

    @staticmethod
    def nemo() -> PoseConfig:
        """NeMo's own schedule: 144 initial poses, the best one refined by 300 Adam steps with
        decays at 100 and 200."""
        return PoseConfig(steps=300, starts=1)

    def initial_poses(self, device: Any = None) -> Any:
        """``(P, 4)`` float32 torch tensor of the grid of initial poses on ``device`` (a
        ``torch.device`` or its name; ``None``: the CPU)."""
        import torch  # the configuration itself stays torch-free (nvsm --help)

        from nvsm.geometry import make_poses

        dev = torch.device("cpu") if device is None else torch.device(device)
        az = torch.arange(self.azimuths, dtype=torch.float64, device=dev) * (2 * math.pi / self.azimuths)
        el = torch.tensor(self.elevations_deg, dtype=torch.float64, device=dev).deg2rad()
        th = torch.tensor(self.thetas_deg, dtype=torch.float64, device=dev).deg2rad()
        a, e, t = torch.meshgrid(az, el, th, indexing="ij")
        return make_poses(a.reshape(-1), e.reshape(-1), t.reshape(-1), self.distance, dtype=torch.float32, device=dev)
