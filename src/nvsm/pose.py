r"""Render-and-compare pose estimation with the neural cuboid (NeMo's inference, batched).

Given an image's unit feature map ``F`` (``(D, h, w)`` at stride 8), the vertex features ``m``
(:class:`nvsm.memory.VertexMemory`) and the clutter vector ``c`` (:class:`nvsm.memory.ClutterBank`),
the loss of a pose ``p`` is NeMo's outlier-robust feature agreement, averaged over all cells::

    L(p) = 1 - mean_{h,w} ReLU( <R_p(h,w), F(h,w)> - <F(h,w), c> )

where ``R_p`` is the cuboid's feature map rendered at ``p`` (zero where nothing is rendered). Because
rendering is barycentric interpolation, ``<R_p, F>`` at a pixel equals ``sum_k lambda_k <m_{v_k}, F>``:
the per-vertex similarities ``S = m F`` (``(V, h w)``) are computed once per image, and each pose
only gathers three of them per covered cell. That makes scoring the initial grid (default: NeMo's
144 poses = 12 azimuths x 4 elevations x 3 in-plane rotations, whose rasterisation is shared by all
images) and every refinement step cheap.

The best grid pose is refined with Adam on (azimuth, elevation, theta, distance), all images of a
batch at once. The confidence of a prediction is ``1 - L`` at the final pose.

**Devices.** An estimator computes on the device of the vertices it is given (for
:meth:`nvsm.model.PoseModel.estimator`, the model's device: CPU or CUDA): its mesh, vertex and
clutter features, initial grid and rasterised grid live there, feature maps given on another
device are moved there, and results are returned there. The scoring and the refinement run in
float32 (never under autocast); only the backbone that makes the feature maps may run in mixed
precision. ``backend="auto"`` rasterises with the ``gl`` backend on the CPU and the ``torch`` one
elsewhere (:func:`nvsm.render.get_rasterizer`).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import torch

from nvsm import frontback
from nvsm.checks import check_shape
from nvsm.configs.pose import PoseConfig
from nvsm.geometry import Camera, flip_poses, pose_to_rotation, rotation_error
from nvsm.render import rasterize
from nvsm.threads import threads_of_config

log = logging.getLogger(__name__)


@dataclass
class PoseResult:
    """Predictions for a batch: ``poses (B, 4)``, ``confidence (B,)`` (``1 - loss``), the best
    initial pose ``init (B, 4)`` and ``failed`` (bool ``(B,)``: the refinement produced NaN and the
    initial pose was kept), all on the estimator's device."""

    poses: torch.Tensor
    confidence: torch.Tensor
    init: torch.Tensor
    failed: torch.Tensor = field(default_factory=lambda: torch.zeros(0, dtype=torch.bool))
    turned: torch.Tensor | None = None
    """With ``PoseConfig.frontback``: ``(B,)`` int64, 0 where the prediction was kept, ``k >= 1`` where
    front/back candidate ``k - 1`` (:func:`nvsm.frontback.twin_poses`) replaced it."""
    before: torch.Tensor | None = None
    """With ``PoseConfig.frontback``: ``(B, 4)`` the poses before the front/back decision."""


class PoseEstimator:
    """Render-and-compare on features (see the module docstring).

    Args:
        vertices: ``(V, 3)`` cuboid vertices; their device is the estimator's (:attr:`device`).
        faces: ``(F, 3)``.
        memory: ``(V, D)`` vertex features.
        clutter: ``(D,)`` clutter vector or ``None``.
        camera: the camera of the **feature grid** (e.g. ``crop_camera.for_stride(8)``).
        config: the schedule.
        imagenet_features: the features are ImageNet trunk maps (``init_score="auto"`` then ranks the grid
            by the object score).
    """

    def __init__(
        self,
        vertices: torch.Tensor,
        faces: torch.Tensor,
        memory: torch.Tensor,
        clutter: torch.Tensor | None,
        camera: Camera,
        config: PoseConfig | None = None,
        imagenet_features: bool = False,
    ):
        self.cfg = config or PoseConfig()
        self.vertices = vertices.float()
        dev = self.vertices.device
        self.faces = faces.long().to(dev)
        check_shape(memory, [self.vertices.shape[0], "D"], "memory")
        self.memory = memory.detach().float().to(dev)
        self.clutter = None if (clutter is None or not self.cfg.use_clutter) else clutter.detach().float().to(dev)
        self.camera = camera.to(dev)
        if self.cfg.init_score not in ("auto", "loss", "object"):
            raise ValueError(f"init_score: 'auto', 'loss' or 'object', got {self.cfg.init_score!r}")
        self.object_score = self.cfg.init_score == "object" or (self.cfg.init_score == "auto" and imagenet_features)
        self.init_poses = self.cfg.initial_poses(dev)
        with torch.no_grad():
            frags, _, _ = rasterize(self.vertices, self.faces, self.init_poses, camera, self.cfg.backend)
            self._init_flip = None
            if self.cfg.flip_test:  # the grid's mirrored poses, scored on the mirrored image
                self._init_flip, _, _ = rasterize(
                    self.vertices, self.faces, flip_poses(self.init_poses), camera, self.cfg.backend
                )
        self._init = frags
        self._norms: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}

    @property
    def device(self) -> torch.device:
        """Where the estimator computes and returns its results (its vertices' device)."""
        return self.vertices.device

    # ---------------------------------------------------------------- scoring
    def _similarities(self, fmaps: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(S (B, V, N), clutter similarity (B, N))`` of ``(B, D, h, w)`` maps (moved to :attr:`device`)."""
        b, d, h, w = fmaps.shape
        if (h, w) != tuple(self.camera.image_size):
            raise ValueError(f"fmaps: feature maps are {h}x{w} but the pose camera's grid is {self.camera.image_size}")
        flat = fmaps.to(self.device).reshape(b, d, h * w).float()
        s = torch.einsum("vd,bdn->bvn", self.memory, flat)  # (B, V, N)
        if self.clutter is not None:
            clu = torch.einsum("d,bdn->bn", self.clutter, flat)
        else:
            clu = torch.zeros(b, h * w, device=flat.device)
        return s, clu

    def _loss(
        self,
        s: torch.Tensor,
        clu: torch.Tensor,
        pix: torch.Tensor,
        face: torch.Tensor,
        bary: torch.Tensor,
        n_poses: int,
        img_of_pose: torch.Tensor,
    ) -> torch.Tensor:
        """Loss per pose. ``pix`` flat indices into ``n_poses * N``; ``img_of_pose`` (n_poses,) image index."""
        n = s.shape[2]
        pose_i = torch.div(pix, n, rounding_mode="floor")
        cell = pix - pose_i * n
        img = img_of_pose[pose_i]
        vid = self.faces[face]  # (P, 3)
        obj = (bary * s[img[:, None], vid, cell[:, None]]).sum(-1)  # (P,)
        c = clu[img, cell]
        covered = torch.zeros(n_poses, device=s.device).index_add(0, pose_i, torch.relu(obj - c) - torch.relu(-c))
        base = torch.relu(-clu).sum(1)[img_of_pose]  # uncovered cells contribute ReLU(0 - clu)
        return 1.0 - (covered + base) / n

    def _object_loss(
        self, s: torch.Tensor, pix: torch.Tensor, face: torch.Tensor, bary: torch.Tensor, n_poses: int
    ) -> torch.Tensor:
        """``1 -`` the mean over covered cells of ``<R(h,w) / |R(h,w)|, F(h,w)>`` per pose, for one image
        (``s (1, V, N)``)."""
        n = s.shape[2]
        pose_i = torch.div(pix, n, rounding_mode="floor")
        cell = pix - pose_i * n
        vid = self.faces[face]  # (P, 3)
        dot = (bary * s[0][vid, cell[:, None]]).sum(-1)
        cached = self._norms.get(id(pix))
        if cached is None or cached[0] is not pix:  # |R(h, w)| depends on the poses only: once per grid
            norm = (bary[..., None] * self.memory[vid]).sum(1).norm(dim=-1).clamp(min=1e-6)
            self._norms[id(pix)] = (pix, norm)
        else:
            norm = cached[1]
        tot = torch.zeros(n_poses, device=s.device).index_add(0, pose_i, dot / norm)
        cnt = torch.zeros(n_poses, device=s.device).index_add(0, pose_i, torch.ones_like(dot))
        return 1.0 - tot / cnt.clamp(min=1.0)

    @torch.no_grad()
    def score_grid(self, fmaps: torch.Tensor, mirrored: bool = False) -> torch.Tensor:
        """``(B, P)`` loss of every initial pose for every image (``PoseConfig.init_score``); with
        ``mirrored``, ``fmaps`` are the mirrored images' features and pose ``j`` is scored at its
        mirror ``flip_poses(init_poses[j])`` (needs ``PoseConfig.flip_test``)."""
        s, clu = self._similarities(fmaps)
        b = s.shape[0]
        p = self.init_poses.shape[0]
        fr = self._init
        if mirrored:
            if self._init_flip is None:
                raise ValueError("score_grid(mirrored=True) needs PoseConfig.flip_test")
            fr = self._init_flip
        out = []
        for i in range(b):
            if self.object_score:
                out.append(self._object_loss(s[i : i + 1], fr.pix, fr.pix_face, fr.bary, p))
            else:
                zero = torch.zeros(p, dtype=torch.long, device=s.device)
                out.append(self._loss(s[i : i + 1], clu[i : i + 1], fr.pix, fr.pix_face, fr.bary, p, zero))
        return torch.stack(out)

    def select_starts(self, grid: torch.Tensor) -> torch.Tensor:
        """``(B, S)`` indices (on ``grid``'s device) of the starting grid poses: greedily the lowest
        losses, each at least ``start_separation_deg`` (rotation error) from those already chosen.
        With ``starts > 1`` the greedy choice is a Python loop, made on a CPU copy of ``grid`` (no
        device synchronisation per comparison); the choice is the same on every device."""
        k = max(1, min(self.cfg.starts, grid.shape[1]))
        if k == 1:
            return grid.argmin(1, keepdim=True)
        if not hasattr(self, "_grid_dist"):
            rot = pose_to_rotation(self.init_poses.double().cpu())  # cpu: the greedy loop below
            self._grid_dist = rotation_error(rot[:, None], rot[None, :])  # (P, P)
        sep = math.radians(self.cfg.start_separation_deg)
        out = []
        for row in grid.cpu():  # cpu: a Python loop over the ranks
            order = torch.argsort(row)
            chosen = [int(order[0])]
            for j in order[1:].tolist():
                if len(chosen) == k:
                    break
                if all(self._grid_dist[j, c] >= sep for c in chosen):
                    chosen.append(j)
            while len(chosen) < k:  # tiny grids: repeat the best
                chosen.append(chosen[0])
            out.append(chosen)
        return torch.tensor(out, dtype=torch.long, device=grid.device)

    def refine(
        self, fmaps: torch.Tensor, init: torch.Tensor, steps: int | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Adam refinement of ``(B, 4)`` initial poses.

        Args:
            fmaps: ``(B, D, h, w)`` feature maps (any device: moved to :attr:`device`).
            init: ``(B, 4)`` initial poses (any device).
            steps: Adam steps (``None``: ``config.steps``).

        Returns:
            ``(poses (B, 4), loss (B,), failed (B,) bool)`` on :attr:`device`, float32: a pose whose
            parameters became non-finite during the steps is reset to its initial value (and ``failed``)."""
        steps = self.cfg.steps if steps is None else steps
        s, clu = self._similarities(fmaps)
        b = s.shape[0]
        init = init.to(self.device)
        params = init.detach().clone().float().requires_grad_(True)
        img = torch.arange(b, device=s.device)
        failed = torch.zeros(b, dtype=torch.bool, device=s.device)
        if steps == 0:
            with torch.no_grad():
                return params.detach(), self._pose_loss(params, s, clu, img), failed
        opt = torch.optim.Adam([params], lr=self.cfg.lr, betas=self.cfg.betas)
        miles = sorted({max(1, int(round(m * steps))) for m in self.cfg.milestones})
        sched = torch.optim.lr_scheduler.MultiStepLR(opt, milestones=miles, gamma=self.cfg.decay)
        with torch.enable_grad():
            self._adam(params, init, s, clu, img, opt, sched, steps, failed)
        with torch.no_grad():
            final = self._pose_loss(params, s, clu, img)
        out = params.detach().clone()
        out[:, 0] = torch.remainder(out[:, 0], 2 * math.pi)
        return out, final, failed

    def _adam(self, params, init, s, clu, img, opt, sched, steps: int, failed: torch.Tensor) -> None:
        """``steps`` Adam steps on ``params`` in place; marks in ``failed`` (in place) the poses reset
        to ``init`` because they went non-finite."""
        for _ in range(steps):
            loss = self._pose_loss(params, s, clu, img)
            opt.zero_grad()
            loss.sum().backward()
            opt.step()
            sched.step()
            with torch.no_grad():
                bad = ~torch.isfinite(params).all(1)
                if bad.any():
                    failed |= bad
                    params[bad] = init[bad].float()
                params[:, 3].clamp_(min=1.5)  # keep the camera outside the object

    def _pose_loss(self, poses: torch.Tensor, s: torch.Tensor, clu: torch.Tensor, img: torch.Tensor) -> torch.Tensor:
        frags, _, _ = rasterize(self.vertices, self.faces, poses, self.camera, self.cfg.backend)
        return self._loss(s, clu, frags.pix, frags.pix_face, frags.bary, poses.shape[0], img)

    @threads_of_config
    def __call__(self, fmaps: torch.Tensor, mirrored: torch.Tensor | None = None) -> PoseResult:
        """Estimate the pose of each image from its ``(B, D, h, w)`` feature map (any device: moved to
        :attr:`device`, where the :class:`PoseResult` is returned).

        ``mirrored``: the ``(B, D, h, w)`` features of the horizontally mirrored images (the crop
        flipped, not the features), required with ``PoseConfig.flip_test`` and refused without it.

        Raises:
            ValueError: ``mirrored`` missing with ``flip_test``, given without it, or of another shape.
        """
        check_shape(fmaps, ["B", self.memory.shape[1], "h", "w"], "fmaps")
        if self.cfg.flip_test != (mirrored is not None):
            raise ValueError(
                "mirrored: the mirrored images' features are needed with PoseConfig.flip_test and only then "
                f"(flip_test={self.cfg.flip_test}, mirrored {'given' if mirrored is not None else 'missing'})"
            )
        fmaps = fmaps.to(self.device)
        grid = self.score_grid(fmaps)
        if mirrored is not None:
            if mirrored.shape != fmaps.shape:
                raise ValueError(f"mirrored: shape {tuple(mirrored.shape)}, not the features' {tuple(fmaps.shape)}")
            grid = 0.5 * (grid + self.score_grid(mirrored, mirrored=True))
        b = grid.shape[0]
        starts = self.select_starts(grid)  # (B, S) grid indices
        k = starts.shape[1]
        inits = self.init_poses[starts]  # (B, S, 4)
        fm_rep = fmaps.repeat_interleave(k, dim=0)
        poses_all, loss_all, failed_all = self.refine(fm_rep, inits.reshape(b * k, 4))
        failed_all = failed_all.reshape(b, k)
        loss_all = torch.where(torch.isfinite(loss_all), loss_all, torch.full_like(loss_all, float("inf"))).reshape(
            b, k
        )
        pick = loss_all.argmin(1)
        ar = torch.arange(b, device=fmaps.device)
        poses = poses_all.reshape(b, k, 4)[ar, pick]
        loss = loss_all[ar, pick]
        init = inits[ar, pick]
        best = starts[ar, pick]
        failed = failed_all[ar, pick] | ~torch.isfinite(poses).all(1) | ~torch.isfinite(loss)
        if failed.any():
            log.warning("pose refinement produced NaN for %d image(s); keeping their initial poses", int(failed.sum()))
            poses = torch.where(failed[:, None], init, poses)
            loss = torch.where(failed, grid.gather(1, best[:, None])[:, 0], loss)
        turned = before = None
        if self.cfg.frontback:  # the front/back decision (nvsm.frontback)
            before = poses
            poses, loss, turned = frontback.decide(
                self, fmaps, poses, loss, self.cfg.frontback_diagonal, self.cfg.frontback_steps
            )
        return PoseResult(poses=poses, confidence=1.0 - loss, init=init, failed=failed, turned=turned, before=before)
