r"""The Python API: load a trained run, predict the pose of objects in photographs, evaluate a run.

::

    import nvsm
    from PIL import Image

    run = nvsm.load_run("runs/demo/nvsm")           # a run folder or its model.pt
    pose = run.predict(Image.open("car.jpg"), box=(120, 80, 610, 330))
    pose.azimuth, pose.elevation, pose.theta          # radians, relative to the ray through the box centre
    pose.rotation                                     # 3x3, object -> the photo's camera (PASCAL3D+ axes)
    metrics = nvsm.evaluate(run, "data/synth", "test")  # the dict `nvsm eval` writes
    run = nvsm.fit("run.yaml", out="runs/car")        # train (as `nvsm train --config run.yaml`), then load

**From a photo to the model's crop.** The box ``(x0, y0, x1, y1)`` (photo pixels, continuous
coordinates of :mod:`nvsm.geometry`, clipped to the photo; the whole image when no box is given) is
cut out and normalised exactly as ``nvsm data photos`` does (:func:`nvsm.data.photos.photo_crop`, on
the converters' :func:`nvsm.geometry.normalise_crop`): centred on the box centre and scaled so that
the object looks as if it were at distance 5 seen with focal 3000 times the model's crop scale. A
photo has no distance, so the scale comes from the box: it is matched to the category's reference
box (``fit="object"``, :func:`nvsm.data.photos.reference_box`). The crop does not depend on the focal.

**Poses.** ``azimuth``, ``elevation`` and ``theta`` are PASCAL3D+'s viewpoint (:mod:`nvsm.geometry`)
as seen by the virtual camera that looks along the ray through the box centre (the crop's camera).
``rotation`` is the object's rotation in the photo's camera frame, ``X_cam = rotation @ X_object``,
PASCAL3D+ camera axes (``x`` right, ``y`` up, looking along ``-z``; ``rotation_opencv`` gives OpenCV's
``y`` down, ``z`` forward), from :func:`nvsm.geometry.viewpoint_to_camera_rotation` -- the relation the
KITTI converter uses the other way round. The photo's camera has its principal point at the image
centre and the given focal length; ``distance`` (camera centre to object centre, object units) is
the refined distance in the crop scaled back to the photo, so it is proportional to the focal.

**Default focal length.** Without ``focal`` the photo is given a field of view of
:data:`nvsm.data.photos.DEFAULT_FOV_DEG` (55 degrees) across its **longer** side, the default of
``nvsm data photos``: a phone's main camera (about 26 mm equivalent) covers 65-70 degrees across the
long side of its 4:3 frame and a "normal" 50 mm lens about 40 degrees; web photos are often zoomed or
cropped, so 55 degrees sits between the two (across the longer side, so that a portrait photo gets
the focal of its landscape twin). The focal changes neither the crop nor the viewpoint relative to
the ray: it changes the ray (for a box at the image's edge by ``FOV/2`` minus the true half-angle,
a few degrees for a FOV off by 10) and scales the distance.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Sequence
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import torch

from nvsm import dist
from nvsm.config import RunConfig
from nvsm.data.format import CROP_SIZES, Dataset, crop_size
from nvsm.data.photos import default_focal, photo_crop, reference_box
from nvsm.detect import Detector
from nvsm.devices import check_device as train_check_device
from nvsm.devices import feature_autocast
from nvsm.evaluation import evaluate as evaluate_model
from nvsm.geometry import (
    CANONICAL_FOCAL,
)
from nvsm.io import write_text
from nvsm.mesh import CATEGORY_DIMENSIONS
from nvsm.methods import get_method, pose_model_methods
from nvsm.model import PoseModel
from nvsm.photo_pose import MIN_BOX_SIDE, Box, PosePrediction, PreparedCrop, _boxes_for, _focals_for, as_pil, check_box
from nvsm.pose import PoseConfig, PoseEstimator
from nvsm.threads import cpu_threads

__all__ = [
    "MIN_BOX_SIDE",
    "Box",
    "PosePrediction",
    "PreparedCrop",
    "LoadedRun",
    "as_pil",
    "check_box",
    "check_device",
    "load_run",
    "evaluate",
    "as_run_config",
    "train_run",
    "fit",
]

log = logging.getLogger(__name__)


def check_device(device: str | torch.device | None) -> torch.device:
    """``device`` as a ``torch.device`` (``None``: the CPU); :func:`nvsm.train.check_device`.

    Raises:
        ValueError: not a device, or CUDA/MPS asked for where there is none.
    """
    return train_check_device("cpu" if device is None else str(device), "device")


class LoadedRun:
    """A trained run, ready to predict (made by :func:`load_run`).

    Attributes:
        path: the checkpoint file.
        model: the :class:`~nvsm.model.PoseModel` (eval mode).
        method: ``"nemo"`` or ``"nvsm"``.
        category: the object category it was trained on.
        checkpoint: the checkpoint's metadata (everything but the weights).
        pose_config: the render-and-compare schedule of :meth:`predict` (the default of ``nvsm eval``).
        amp: run the backbone under float16 autocast on CUDA (default ``True``; ignored on the CPU).
        detector: what ``predict(..., box="detect")`` finds the objects with: a callable ``PIL.Image
            -> list of`` :class:`nvsm.detect.Detection` (default: :class:`nvsm.detect.Detector` with
            :class:`~nvsm.detect.DetectConfig`'s defaults, built on first use).
        threads: CPU intra-op threads of :meth:`predict` (backbone and fitting; default 1,
            :func:`nvsm.threads.cpu_threads`: one crop's convolutions are too small to share, and
            on the 2-core VM torch's 2 threads cost several times the CPU time); ``None``: torch's setting.
    """

    def __init__(self, model: PoseModel, checkpoint: dict[str, Any], path: Path):
        self.model = model.eval()
        self.path = Path(path)
        self.method = str(checkpoint.get("method"))
        self.category = model.config.category
        self.checkpoint = {k: v for k, v in checkpoint.items() if k != "state"}
        self.pose_config = PoseConfig()
        self.amp = True
        self.detector: Any = None
        self.threads: int | None = 1
        self._estimators: dict[str, PoseEstimator] = {}
        self._reference: tuple[float, float] | None = None
        want = crop_size(self.category, self.crop_scale) if self.category in CROP_SIZES else None
        if want is not None and tuple(want) != self.crop_size:
            raise ValueError(
                f"{path}: the model's crops are {self.crop_size}, not {tuple(want)} (the size "
                f"photo crops of {self.category!r} at scale {self.crop_scale:g} get)"
            )

    def __repr__(self) -> str:
        return f"LoadedRun({str(self.path)!r}, method={self.method!r}, category={self.category!r})"

    @property
    def crop_size(self) -> tuple[int, int]:
        """``(H, W)`` of the model's normalised crops."""
        return tuple(self.model.config.crop_size)  # type: ignore[return-value]

    @property
    def crop_scale(self) -> float:
        """The crops' focal over 3000 (NeMo's full-size crops: 1)."""
        return float(self.model.config.focal) / CANONICAL_FOCAL

    @property
    def reference_box(self) -> tuple[float, float]:
        """``(W_ref, H_ref)`` crop pixels a box is matched to (:func:`nvsm.data.photos.reference_box`):
        of the category's default cuboid, or for a category without one (chair, sofa, ...) of the
        model's own cuboid (:attr:`nvsm.model.ModelConfig.cuboid_ranges`)."""
        if self._reference is None:
            own = None if self.category in CATEGORY_DIMENSIONS else self.model.config.cuboid_ranges
            self._reference = reference_box(self.category, self.crop_scale, ranges=own)
        return self._reference

    def estimator(self) -> PoseEstimator:
        """The render-and-compare estimator for :attr:`pose_config` on the model's device (built once
        per schedule and device: it rasterises the initial pose grid)."""
        key = f"{self.model.device}|{asdict(self.pose_config)!r}"
        if key not in self._estimators:
            self._estimators = {key: self.model.estimator(self.pose_config)}
        return self._estimators[key]

    def prepare(self, image, box: Sequence[float] | None = None, focal: float | None = None) -> PreparedCrop:
        """The normalised crop :meth:`predict` estimates from, with what relates it to the photo.

        Args:
            image, box, focal: as :meth:`predict` (one image).

        Raises:
            ValueError, TypeError: as :func:`as_pil` and :func:`check_box`; a non-positive focal.
        """
        img = as_pil(image)
        b = check_box(box, img.size)
        if focal is not None and (
            isinstance(focal, bool) or not isinstance(focal, (int, float)) or not (math.isfinite(focal) and focal > 0)
        ):
            raise ValueError(f"focal: must be a positive number of pixels, got {focal!r}")
        f = default_focal(*img.size) if focal is None else float(focal)
        pc = photo_crop(img, b, self.category, self.crop_scale, focal=f, reference=self.reference_box)
        return PreparedCrop(pc.crop, pc.info, pc.box, f, pc.distance_est, (img.height, img.width))

    @torch.no_grad()
    def predict(
        self,
        image,
        box: Sequence[float] | None = None,
        focal: float | None = None,
        device: str | torch.device | None = None,
    ):
        """Estimate the pose of the object in a photo (or in each of a list of photos).

        Args:
            image: a ``PIL.Image``, an ``(H, W, 3)`` uint8 array or an image path; or a list of them
                (predicted as one batch).
            box: ``(x0, y0, x1, y1)`` photo pixels around the object; ``None``: the whole image;
                ``"detect"``: every object :attr:`detector` finds. For a list of images, ``None``,
                ``"detect"`` or a list with one box (or ``None``) per image.
            focal: the photo's focal length in pixels; ``None``: :func:`nvsm.data.photos.default_focal`
                (a 55-degree field of view across the longer side). A number, or a list of them.
            device: where the backbone and the pose fitting run (``None``: the CPU); the model is
                moved there (see :meth:`predict_prepared`).

        Returns:
            A :class:`PosePrediction`, or a list of them for a list of images. With ``box="detect"``:
            a list of them, one per object found (best detector score first, with ``score`` and
            ``label``), or a list of such lists for a list of images.

        Raises:
            ValueError: a bad image, box, focal or device (naming the image's index in a list).
            TypeError: an image of an unsupported type.
        """
        single = not isinstance(image, (list, tuple))
        images = [image] if single else list(image)
        n = len(images)
        focals = [focal] if single else _focals_for(focal, n)
        dev = check_device(device)
        if isinstance(box, str):
            if box != "detect":
                raise ValueError(f"box: (x0, y0, x1, y1), None or 'detect', got {box!r}")
            found = [self._predict_detected(im, f, dev) for im, f in zip(images, focals)]
            return found[0] if single else found
        boxes = [box] if single else _boxes_for(box, n)
        prepared = []
        for i, (im, b, f) in enumerate(zip(images, boxes, focals)):
            try:
                prepared.append(self.prepare(im, b, f))
            except (ValueError, TypeError) as exc:
                if single:
                    raise
                raise type(exc)(f"image {i}: {exc}") from None
        out = self.predict_prepared(prepared, dev)
        return out[0] if single else out

    def _predict_detected(self, image, focal, device) -> list[PosePrediction]:
        """The poses of every object :attr:`detector` finds in one image (``predict(box="detect")``)."""
        img = as_pil(image)
        if self.detector is None:
            self.detector = Detector(category=self.category).load()
        found = self.detector(img, min_side=MIN_BOX_SIDE)
        prepared = [self.prepare(img, d.box, focal) for d in found]
        preds = self.predict_prepared(prepared, device)
        return [replace(p, score=d.score, label=d.label) for p, d in zip(preds, found)]

    @torch.no_grad()
    def predict_prepared(
        self, prepared: Sequence[PreparedCrop], device: str | torch.device | None = None
    ) -> list[PosePrediction]:
        """Estimate poses from crops made by :meth:`prepare`, in batches of ``pose_config.batch_size``.

        The model is moved to ``device`` (``None``: the CPU) and everything runs there: the backbone
        (float16 autocast on CUDA, :func:`nvsm.devices.feature_autocast`) and the render-and-compare
        fitting (float32, :meth:`estimator`); only each batch's poses come back to the CPU, to make
        the predictions.

        Raises:
            ValueError: a bad device.
        """
        dev = check_device(device)
        if not prepared:
            return []
        if self.model.device != dev:  # .to() walks every module: about 20 ms a call on the CPU
            self.model.to(dev)
        est = self.estimator()
        bs = max(1, self.pose_config.batch_size)
        out = []
        for s in range(0, len(prepared), bs):
            part = prepared[s : s + bs]
            x = torch.stack([c.tensor() for c in part]).to(dev)
            with cpu_threads(self.threads, dev), feature_autocast(dev, self.amp):
                fmaps = self.model.features(x)
                mirrored = self.model.features(x.flip(-1)) if self.pose_config.flip_test else None
            res = est(fmaps.float(), None if mirrored is None else mirrored.float())
            poses, conf, failed = res.poses.cpu(), res.confidence.cpu(), res.failed.cpu()  # cpu: the predictions
            out += [c.prediction(poses[j], float(conf[j]), bool(failed[j])) for j, c in enumerate(part)]
        return out


def load_run(path: str | Path) -> LoadedRun:
    """Load a trained run for prediction.

    Args:
        path: a run folder (``nvsm train --out``) or its ``model.pt``.

    Returns:
        A :class:`LoadedRun` (its ``predict`` estimates poses of photos).

    Raises:
        ValueError: no ``model.pt`` (an unfinished run), a classification-baseline (Spec/Gene) run, a
            file that is not an nvsm checkpoint (naming it), or a method other than NeMo, NVSM or anchors.
    """
    p = Path(path)
    ck_path = p / "model.pt" if p.is_dir() else p
    if p.is_dir() and not ck_path.exists():
        if (p / "classifier.pt").exists():
            raise ValueError(
                f"{p}: a classification-baseline run (Spec/Gene, classifier.pt); "
                "load_run loads NeMo and NVSM runs (model.pt)"
            )
        hint = " (is the run finished? nvsm train writes it at the end)" if (p / "checkpoint.pt").exists() else ""
        raise ValueError(f"{p}: no model.pt{hint}")
    if not ck_path.exists():
        raise ValueError(f"{path}: no such run folder or model.pt")
    model, ck = PoseModel.load(ck_path)
    loadable = pose_model_methods()  # the registry's methods with a PoseModel model.pt
    if ck.get("method") not in loadable:
        raise ValueError(f"{ck_path}: a {ck.get('method')!r} run; load_run loads {', '.join(loadable)} runs")
    return LoadedRun(model, ck, ck_path)


def _check_eval_options(schedule: str, limit: int | None, steps: int | None, starts: int | None) -> None:
    """Refuse :func:`evaluate`'s options that no schedule takes (the messages name the option).

    Raises:
        ValueError: an unknown schedule, ``limit < 1``, ``steps < 0`` (or ``steps`` with the ``nemo``
            schedule), ``starts < 1``.
    """
    if schedule not in ("default", "nemo"):
        raise ValueError(f"schedule: 'default' or 'nemo', got {schedule!r}")
    if limit is not None and limit < 1:
        raise ValueError(f"limit: must be at least 1, got {limit}")
    if steps is not None and steps < 0:
        raise ValueError(f"steps: must be at least 0, got {steps}")
    if steps is not None and schedule == "nemo":
        raise ValueError(f"steps: the 'nemo' schedule has its own 300 steps; give steps={steps} with the default one")
    if starts is not None and starts < 1:
        raise ValueError(f"starts: must be at least 1, got {starts}")


def _eval_pose_config(
    schedule: str,
    steps: int | None,
    starts: int | None,
    backend: str,
    flip_test: bool,
    front_back: bool,
    front_back_diagonal: bool,
) -> PoseConfig:
    """The :class:`~nvsm.pose.PoseConfig` of :func:`evaluate`'s options (checked by
    :func:`_check_eval_options`): the schedule's, with the options given set on it."""
    pc = PoseConfig.nemo() if schedule == "nemo" else PoseConfig()
    if steps is not None:
        pc.steps = steps
    pc.backend = backend
    if starts is not None:
        pc.starts = starts
    pc.flip_test = bool(flip_test)
    pc.frontback = bool(front_back or front_back_diagonal)
    pc.frontback_diagonal = bool(front_back_diagonal)
    return pc


def evaluate(
    run: LoadedRun | str | Path,
    data: str | Path | Dataset,
    split: str = "test",
    *,
    schedule: str = "default",
    steps: int | None = None,
    starts: int | None = None,
    backend: str = PoseConfig.backend,
    limit: int | None = None,
    device: str = "cpu",
    progress: bool = True,
    amp: bool = True,
    flip_test: bool = PoseConfig.flip_test,
    front_back: bool = PoseConfig.frontback,
    front_back_diagonal: bool = PoseConfig.frontback_diagonal,
) -> dict[str, Any]:
    """Evaluate a run on a dataset split: the metrics dict ``nvsm eval`` writes as JSON.

    Args:
        run: a :class:`LoadedRun` or a path for :func:`load_run`.
        data: a dataset folder (or :class:`~nvsm.data.format.Dataset`) holding the run's category.
        split: the split name.
        schedule: ``"default"`` (144 initial poses + ``steps`` Adam steps, 30 unless given) or
            ``"nemo"`` (NeMo's 300 steps).
        steps, starts, backend: :class:`~nvsm.pose.PoseConfig` overrides (``backend``, ``flip_test``,
            ``front_back`` and ``front_back_diagonal`` default to the :class:`~nvsm.pose.PoseConfig` fields'
            defaults, read from the class: one default per setting).
        flip_test: test-time mirroring of the initial grid (:attr:`nvsm.pose.PoseConfig.flip_test`).
        front_back, front_back_diagonal: the front/back decision (:attr:`nvsm.pose.PoseConfig.frontback`,
            :mod:`nvsm.frontback`) and its mirrored candidates.
        limit: evaluate only the first ``limit`` records.
        device: where the backbone and the pose estimation run (``"cpu"``, ``"cuda"``, ``"cuda:1"``, ...).
        progress: tqdm progress bars.
        amp: the backbone under float16 autocast on CUDA (ignored on the CPU); scoring and
            refinement are float32 always.

    Returns:
        :func:`nvsm.train.evaluate`'s dict (``overall``, ``by_occlusion``, ``predictions``, ...) plus
        ``run``, ``data``, ``split``, ``method``, ``category`` and ``schedule``.

    Raises:
        ValueError: a bad run, dataset, split, schedule, ``limit < 1``, ``steps < 0`` (or ``steps`` with the
            ``nemo`` schedule), ``starts < 1`` or device.
    """
    loaded = run if isinstance(run, LoadedRun) else load_run(run)
    ds = data if isinstance(data, Dataset) else Dataset(data)
    _check_eval_options(schedule, limit, steps, starts)
    check_device(device)
    sp = ds.split(loaded.category, split)
    if not sp.records:
        raise ValueError(f"{sp.root}: split {loaded.category}/{split} has no images to evaluate")
    pc = _eval_pose_config(schedule, steps, starts, backend, flip_test, front_back, front_back_diagonal)
    recs = list(sp.records)[:limit] if limit else None
    t0 = time.perf_counter()
    res = evaluate_model(loaded.model, sp, pc, device=device, progress=progress, records=recs, amp=amp)
    log.debug("evaluated %s in %.1f s", loaded.path, time.perf_counter() - t0)
    if isinstance(run, LoadedRun):
        run_name = str(loaded.path.parent if loaded.path.name == "model.pt" else loaded.path)
    else:
        run_name = str(run)
    res.update(
        {
            "run": run_name,
            "data": str(ds.root if isinstance(data, Dataset) else data),
            "split": split,
            "method": loaded.method,
            "category": loaded.category,
            "schedule": schedule,
        }
    )
    return res


def as_run_config(config: RunConfig | dict[str, Any] | str | Path) -> RunConfig:
    """``config`` as a :class:`~nvsm.config.RunConfig`: itself, :meth:`RunConfig.from_dict
    <nvsm.config.RunConfig.from_dict>` of a dict of run-file sections, or :meth:`RunConfig.load
    <nvsm.config.RunConfig.load>` of a YAML run file's path.

    Raises:
        TypeError: another type.
        ValueError: as ``RunConfig.from_dict`` / ``RunConfig.load`` (naming the file and the setting).
    """
    if isinstance(config, RunConfig):
        return config
    if isinstance(config, dict):
        return RunConfig.from_dict(config, "config")
    if isinstance(config, (str, Path)):
        return RunConfig.load(config)
    raise TypeError(f"config: a RunConfig, a dict of run-file sections or a YAML path, got {type(config).__name__}")


def _model_stamp(out: Path, model_file: str) -> tuple[int, int, int] | None:
    """``out/model_file``'s (inode, size, mtime), ``None`` without one: whether training wrote it."""
    try:
        st = (out / model_file).stat()
    except OSError:
        return None
    return (st.st_ino, st.st_size, st.st_mtime_ns)


def train_run(config: RunConfig | dict[str, Any] | str | Path, out: str | Path, *, progress: bool = True) -> Path:
    """Train one run into the folder ``out`` exactly as ``nvsm train`` does (the command calls this).

    The method named in the configuration trains (:func:`nvsm.methods.get_method`, its
    :meth:`~nvsm.methods.Method.train`); a run folder holding a checkpoint of the same settings is
    resumed, one of other settings refused. The resolved settings are written as ``out/config.yaml``
    (a run file: ``nvsm train --config out/config.yaml`` or ``train_run("out/config.yaml", ...)``
    reruns it).

    Args:
        config: a :class:`~nvsm.config.RunConfig`, a nested dict of run-file sections
            (:meth:`RunConfig.from_dict <nvsm.config.RunConfig.from_dict>`), or the path of a YAML run
            file (what ``nvsm train --config`` reads).
        out: the run folder.
        progress: tqdm progress bars.

    Returns:
        The run folder.

    Raises:
        ValueError: an unreadable run file, an unknown method/section/setting or a wrong value (naming
            it), a method ``nvsm train`` does not train (``spec``/``gene`` run in ``nvsm bench``), a
            changed configuration over an existing checkpoint.
    """
    cfg = as_run_config(config)
    method = get_method(cfg.method)
    before = _model_stamp(Path(out), method.model_file)
    run = Path(method.train(cfg, out, progress=progress))
    if before is not None and _model_stamp(run, method.model_file) == before:
        return run  # a finished run left alone (or refused): nothing written
    if dist.is_main():  # under torchrun, rank 0 alone writes in the run folder
        write_text(run / "config.yaml", cfg.to_yaml(), "run configuration")
        log.info("trained run %s (settings in %s)", run, run / "config.yaml")
    return run


def fit(config: RunConfig | dict[str, Any] | str | Path, out: str | Path, *, progress: bool = True) -> LoadedRun | Path:
    """Train one run (:func:`train_run`, what ``nvsm train`` does) and return it loaded.

    ::

        import nvsm

        run = nvsm.fit({"method": "nvsm", "data": {"data": "data/synth", "category": "car", "shots": 7}},
                       out="runs/nvsm_car7")
        pose = run.predict("car.jpg", box=(120, 80, 610, 330))

    Named ``fit``, not ``train``: ``nvsm.train`` is the NeMo training module (:mod:`nvsm.train`).

    Args:
        config, out, progress: as :func:`train_run`.

    Returns:
        :func:`load_run` of the run folder (a :class:`LoadedRun`) for the methods whose runs hold a
        pose model (:func:`nvsm.methods.pose_model_methods`: nemo, nvsm, anchors); for a registered
        method whose run folder holds another kind of model, the run folder (a :class:`~pathlib.Path`).

    Raises:
        ValueError: as :func:`train_run`.
    """
    cfg = as_run_config(config)
    run = train_run(cfg, out, progress=progress)
    return load_run(run) if cfg.method in pose_model_methods() else run
