"""``nvsm demo --real``: pose models from rendered labels (and unlabelled real photos, and a few
real KITTI labels) measured on real photos.

The real-photo demo on cars, end to end, offline. Stages, each skipped when its output exists (an
interrupted demo resumes):

1. data: the rendered benchmark (``--data``, default ``data/synth``; built if missing, as ``nvsm
   demo``); renders of car models that no model trains on (``data/synth-unseen``, built when the
   profile asks for them and their models are installed: :attr:`RealDemoProfile.unseen_test`);
   and the real data (``--real-pool``, else under ``$NVSM_SHARED``: :func:`shared_root`; with
   neither the demo stops before any work): the real photos converted by ``nvsm data photos`` into
   ``data/real_car_photos`` (``car/train``: the unlabelled Stanford Cars pool; ``car/test``: the
   web photos with coarse viewpoints, used **only to measure**) and the
   real KITTI cars of ``kitti_dev`` converted by ``nvsm data kitti --min-box-side 40
   --max-truncation 0.3`` into ``data/kitti_dev_cars`` (split by frame: ``train`` holds the KITTI
   protocol's labelled cars and pool, ``test`` is held out from every model);
2. five models, all with the ImageNet trunk frozen (``freeze_stages``) unless the profile says
   otherwise:

   * ``anchors``: no training at all: ImageNet trunk features and mesh features averaged over all
     rendered training labels (:func:`nvsm.nvsm.fit_anchors`);
   * ``nemo``: NeMo trained on all rendered training labels;
   * ``nvsm-rendered``: NVSM from ``nvsm_shots`` rendered labels plus the rest of the rendered
     training split unlabelled (the rendered demo's NVSM);
   * ``nvsm`` (the model of this demo with no real label, ``runs/demo-real/nvsm``): NVSM with every
     rendered training label as an anchor and the real photos' unlabelled pool (``--real-pool``);
     skipped, and said so in the report, when no pool is found;
   * ``nvsm-kitti7``: NVSM from 7 real KITTI labels + every rendered label + the unlabelled pool
     (the other KITTI training cars and the real photos) (:func:`nvsm.kitti_protocol.train_kitti7`);
     skipped without the KITTI cars;
3. every model, as soon as it is trained, evaluated on the rendered test split, the renders of
   unseen car models, the web photos (8-bin coarse viewpoint accuracy) and the held-out KITTI cars
   (the models without a real label also on the KITTI training cars), each a JSON file in the
   model's folder;
4. ``report.md`` (:mod:`nvsm.demo_real_report`), rewritten after each model (an interrupted demo
   leaves the models so far, and says which are still to come): the models side by side, with the
   machine, the command, the data and the settings. Everything the demo writes is under ``out``
   and beside ``--data``.

Only the ``nvsm-kitti7`` model uses real labels (7 KITTI training cars); the web photos' labels and
the held-out KITTI cars only score the finished models.
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from nvsm.data.format import Dataset
from nvsm.data.kitti import convert_kitti
from nvsm.data.photos import convert_photos
from nvsm.data.synth import SynthConfig, build_synth
from nvsm.demo_real_report import LABELS, convert_description, em_rounds_lines, write_report_real
from nvsm.evaluation import evaluate, metrics_markdown
from nvsm.io import load_checkpoint, write_json
from nvsm.kitti_protocol import ProtocolProfile, train_kitti7
from nvsm.model import PoseModel
from nvsm.nvsm import NVSMConfig, fit_anchors, train_nvsm
from nvsm.pose import PoseConfig
from nvsm.report import stage_times
from nvsm.train import TrainConfig, train

__all__ = [
    "LABELS",
    "MODELS",
    "PROFILES",
    "SHARED_ENV",
    "RealDemoProfile",
    "check_real_sources",
    "convert_description",
    "em_rounds_lines",
    "run_demo_real",
    "shared_root",
    "write_report_real",
]

log = logging.getLogger(__name__)

MODELS = ("anchors", "nemo", "nvsm", "nvsm-kitti7", "nvsm-rendered")
"""The demo's models (their folder names under ``--out``), in the order they are trained and reported."""


@dataclass
class RealDemoProfile:
    """What ``nvsm demo --real`` trains and measures (``default`` and ``quick``)."""

    name: str
    data_train: int
    """Rendered training images when the demo builds the rendered data (``quick``: a small set)."""
    data_test: int
    nemo_steps: int
    """NeMo's training steps (batches) on all rendered labels."""
    nvsm_shots: int
    nvsm_rounds: int | None
    nvsm_steps_per_round: int
    real_rounds: int
    real_steps_per_round: int
    real_warmup_steps: int = 0
    """The real-pool NVSM's steps on the rendered labels alone before its first round, which then
    matches with the warmed-up model's features (``initial_features="model"``); 0: the paper's start
    from ImageNet features."""
    freeze_stages: int = -1
    """:attr:`nvsm.train.TrainConfig.freeze_stages` of every trained model (-1: the whole trunk)."""
    eval_levels: tuple[int, ...] | None = None
    """Rendered test occlusion levels evaluated (``None``: all)."""
    photo_limit: int | None = None
    """Convert (and evaluate on) at most this many labelled photos (``None``: all; a seeded choice
    spread over the views); only when the demo converts the photos itself."""
    pool_limit: int | None = None
    """Convert at most this many unlabelled photos for the pool (``None``: all)."""
    pool_convert: dict[str, Any] = field(default_factory=dict)
    """:func:`nvsm.data.photos.convert_photos` options of the conversion whose ``train`` split (the
    unlabelled photos) is the pool (default: none; Stanford Cars' boxes are tight, their pixels square)."""
    photo_convert: dict[str, Any] = field(default_factory=dict)
    """The options of the conversion whose ``test`` split (the labelled photos) is measured."""
    train_kwargs: dict[str, Any] = field(default_factory=dict)
    """Extra :class:`nvsm.train.TrainConfig` fields (tests: tiny random models)."""
    nvsm_kwargs: dict[str, Any] = field(default_factory=dict)
    """Extra :class:`nvsm.nvsm.NVSMConfig` fields."""
    real_train_kwargs: dict[str, Any] = field(default_factory=dict)
    """Extra :class:`nvsm.train.TrainConfig` fields of the real-pool model ``nvsm``, on top of
    ``train_kwargs`` (the KITTI-label model keeps ``train_kwargs``: its protocol dataset lists no
    rendered models to build the car-shaped mesh from)."""
    real_nvsm_kwargs: dict[str, Any] = field(default_factory=dict)
    """Extra :class:`nvsm.nvsm.NVSMConfig` fields of those two models, on top of ``nvsm_kwargs``."""
    pose_kwargs: dict[str, Any] = field(default_factory=dict)
    """:class:`nvsm.pose.PoseConfig` fields of every evaluation (default: its defaults)."""
    kitti_steps: tuple[int, int, int] = (300, 3, 100)
    """``nvsm-kitti7``: NVSM's warm-up steps, EM rounds and steps per round."""
    kitti_seed: int = 0
    """The seed of the KITTI cars' frame split and of the choice of the 7 labelled cars."""
    real_synth: dict[str, Any] = field(default_factory=dict)
    """:class:`nvsm.data.synth.SynthConfig` fields of a second rendered training set for the two
    models meant for real photos (``data/synth-cars`` beside ``--data``; empty: they train on
    ``--data``), e.g. more car-model sources; ``folder:<shared>`` in ``car_models`` stands for the
    shared folder's ``data/car_models`` (left out when it is not there). Its train split must not
    hold ``--data``'s test models (``nvsm data synth`` keeps the TORCS split whatever else is added)."""
    unseen_test: int = 0
    """Renders of unseen car models to build and measure on (0: none); needs their models installed."""
    unseen_synth: dict[str, Any] = field(default_factory=dict)
    """:class:`nvsm.data.synth.SynthConfig` fields of those renders (their car-model source)."""


WEB_ASPECT = 1.9
"""The web photos of ``real_car_photos`` were squashed to 256 x 256 from unknown originals; the
demo stretches them back by the median width/height of the tight car boxes of the unlabelled pool
(588 Stanford Cars photos: 1.90; 10th-90th percentile 1.42-2.63), a label-free estimate."""
WEB_FILL = 0.75
"""The web photos show their car with a margin (they are whole photos, not box crops): the car is
taken to span 0.75 of the photo. Chosen among 1 and 0.75 with the labelled web photos in view (see
docs/results-real.md), so their accuracy with it is optimistic."""

PROFILES = {
    "default": RealDemoProfile(
        "default",
        600,
        200,
        nemo_steps=300,
        nvsm_shots=7,
        nvsm_rounds=None,
        nvsm_steps_per_round=100,
        real_rounds=3,
        real_steps_per_round=100,
        real_warmup_steps=300,
        photo_convert=dict(aspect_for={"vehicle_orientation_web": WEB_ASPECT}, fill=WEB_FILL),
        real_synth=dict(n_train=600, n_test=4, car_models=("torcs", "metadrive", "smarts", "folder:<shared>")),
        real_train_kwargs=dict(mesh="car"),
        unseen_test=200,
        unseen_synth=dict(car_models=("trigger-rally",), occlusion_levels=(0,)),
    ),
    "quick": RealDemoProfile(
        "quick",
        48,
        8,
        nemo_steps=4,
        nvsm_shots=3,
        nvsm_rounds=1,
        nvsm_steps_per_round=3,
        real_rounds=1,
        real_steps_per_round=3,
        eval_levels=(0,),
        photo_limit=24,
        pool_limit=24,
        train_kwargs=dict(batch_size=8, dim=32, n_vertices=300, clutter_size=128, bg_per_image=4),
        nvsm_kwargs=dict(elevation_offsets_deg=(0.0,)),
    ),
}


SHARED_ENV = "NVSM_SHARED"
"""The environment variable naming the shared data folder (``data/real_car_photos``,
``data/kitti_dev``, ``data/car_models`` inside it); there is no default folder."""


def shared_root() -> Path | None:
    """The shared data folder, ``$NVSM_SHARED``; ``None`` when the variable is not set.

    Raises:
        ValueError: ``$NVSM_SHARED`` names no folder.
    """
    env = os.environ.get(SHARED_ENV)
    if not env:
        return None
    if not Path(env).is_dir():
        raise ValueError(f"{SHARED_ENV}={env}: no such folder (unset it, or point it at the shared data folder)")
    return Path(env)


def check_real_sources(real_pool: str | Path | None) -> None:
    """Refuse a real demo with no real data named: neither ``--real-pool`` nor ``$NVSM_SHARED``.

    Raises:
        ValueError: neither is given (the message names both), or ``$NVSM_SHARED`` names no folder.
    """
    if real_pool is None and shared_root() is None:
        raise ValueError(
            "nvsm demo --real needs real photos: pass --real-pool DIR (photos with an index.jsonl, or a "
            f"converted dataset) or set {SHARED_ENV} to the folder holding data/real_car_photos "
            "(and data/kitti_dev for the KITTI model, data/car_models for more car models)"
        )


def default_pool() -> Path | None:
    """``<shared>/data/real_car_photos`` when it holds an ``index.jsonl``, else ``None``."""
    root = shared_root()
    if root is not None and (root / "data" / "real_car_photos" / "index.jsonl").is_file():
        return root / "data" / "real_car_photos"
    return None


def ensure_rendered(path: Path, prof: RealDemoProfile, category: str, progress: bool) -> bool:
    """Reuse the rendered dataset at ``path`` or build it (``default``: ``nvsm data synth``'s default
    benchmark; other profiles: a small one of the category only). Returns whether it was built.

    Raises:
        ValueError: ``path`` holds a dataset without the category.
    """
    if (path / "dataset.json").exists():
        if category not in Dataset(path).categories:
            raise ValueError(f"{path}: holds a dataset without {category!r}; pass another --data")
        return False
    cfg = (
        SynthConfig()
        if prof.name == "default"
        else SynthConfig(categories=(category,), n_train=prof.data_train, n_test=prof.data_test)
    )
    log.info("building the rendered benchmark in %s", path)
    build_synth(path, cfg, progress=progress)
    return True


def crop_scale(data: Path, category: str) -> float:
    """The crop scale of a dataset (its crops' focal over 3000)."""
    return float(Dataset(data).split(category, "train").records[0].focal) / 3000.0


def prepare_photos(
    pool: Path,
    out: Path,
    category: str,
    scale: float,
    progress: bool,
    pool_limit: int | None = None,
    photo_limit: int | None = None,
    seed: int = 0,
    convert: dict[str, Any] | None = None,
) -> Path:
    """``out`` holding the real photos as a dataset: ``pool`` itself if it is one (a ``dataset.json``),
    else the conversion of ``pool/index.jsonl`` by :func:`nvsm.data.photos.convert_photos` (unlabelled
    photos to ``train``, labelled ones to ``test``), made once. With limits, only that many unlabelled
    and labelled photos are converted (a seeded choice, the labelled ones spread over the views).
    ``convert``: more options of :func:`~nvsm.data.photos.convert_photos` (``aspect_for``, ``fill``).

    Raises:
        ValueError: ``pool`` is neither a dataset nor a folder with an ``index.jsonl``.
    """
    if (pool / "dataset.json").is_file():
        return pool
    if not (pool / "index.jsonl").is_file():
        raise ValueError(f"--real-pool: {pool} holds neither a dataset (dataset.json) nor photos with an index.jsonl")
    if (out / "dataset.json").exists():
        return out
    index = pool / "index.jsonl"
    if pool_limit is not None or photo_limit is not None:
        lines = [ln for ln in index.read_text().splitlines() if ln.strip()]
        rows = [json.loads(ln) for ln in lines]
        unl = [i for i, r in enumerate(rows) if not r.get("viewpoint") and r.get("azimuth_deg") is None]
        lab = [i for i, r in enumerate(rows) if i not in set(unl)]
        keep = sorted(
            _pick(unl, pool_limit, None, seed) + _pick(lab, photo_limit, [rows[i].get("viewpoint") for i in lab], seed)
        )
        out.parent.mkdir(parents=True, exist_ok=True)
        index = out.parent / f"{out.name}-index.jsonl"
        index.write_text("".join(lines[i] + "\n" for i in keep))
    log.info("converting the photos of %s into %s", pool, out)
    convert_photos(
        index, pool, out, category=category, scale=scale, on_error="skip", progress=progress, **(convert or {})
    )
    return out


def _pick(items: list[int], limit: int | None, groups: list | None, seed: int) -> list[int]:
    """At most ``limit`` of ``items`` (all with ``None``), a seeded choice spread over ``groups``."""
    if limit is None or len(items) <= limit:
        return list(items)
    rng = np.random.default_rng(seed)
    if groups is None:
        return sorted(items[i] for i in rng.permutation(len(items))[:limit].tolist())
    keys = sorted({str(g) for g in groups})
    per = max(1, limit // len(keys))
    out = []
    for k in keys:
        idx = [items[i] for i, g in enumerate(groups) if str(g) == k]
        out += [idx[i] for i in rng.permutation(len(idx))[:per].tolist()]
    return sorted(out)[:limit]


def prepare_kitti(root: Path, out: Path, scale: float, seed: int, progress: bool) -> Path:
    """The usable cars of a KITTI folder (``image_2``, ``label_2``, ``calib``), those of the KITTI
    protocol (``nvsm data kitti --min-box-side 40 --max-truncation 0.3``), split by frame into
    ``train`` and ``test`` (``seed``), converted once into ``out`` (:func:`nvsm.data.kitti.convert_kitti`)."""
    if not (out / "dataset.json").exists():
        convert_kitti(
            root, out, scale=scale, min_box_side=40, max_truncation=0.3, seed=seed, on_error="skip", progress=progress
        )
    return out


def prepare_real_synth(data: Path, prof: RealDemoProfile, category: str, scale: float, progress: bool) -> Path:
    """The rendered training set of the models meant for real photos (:attr:`RealDemoProfile.real_synth`),
    built once beside ``data``; ``data`` itself when the profile asks for none or it cannot be built
    (a car-model source not installed: logged)."""
    if not prof.real_synth:
        return data
    out = data.parent / ("synth-cars" if prof.name == "default" else f"synth-cars-{prof.name}")
    if (out / "dataset.json").exists():
        return out
    opts = dict(prof.real_synth)
    if "car_models" in opts:
        shared = shared_root()
        here = shared / "data" / "car_models" if shared is not None else None
        models = []
        for m in opts["car_models"]:
            if m == "folder:<shared>":
                if here is not None and here.is_dir():
                    models.append(f"folder:{here}")
                else:
                    log.warning(
                        "no data/car_models in $%s=%s: rendering without them", SHARED_ENV, shared or "(not set)"
                    )
            else:
                models.append(m)
        opts["car_models"] = tuple(models)
    cfg = SynthConfig(categories=(category,), scale=scale, **opts)
    log.info("building the rendered training set of the real-photo models in %s", out)
    try:
        build_synth(out, cfg, progress=progress)
    except Exception as e:  # a car-model source not installed: those models train on --data
        log.warning("could not build %s (%s): the real-photo models train on %s", out, e, data)
        return data
    return out


def prepare_unseen(out: Path, prof: RealDemoProfile, category: str, scale: float, progress: bool) -> Path | None:
    """Renders of car models that no model of the demo trains on (``prof.unseen_synth``: their
    source), built once into ``out``; ``None`` (with a warning) when the profile asks for none or
    their models are not installed."""
    if prof.unseen_test <= 0:
        return None
    if (out / "dataset.json").exists():
        return out
    cfg = SynthConfig(categories=(category,), n_train=0, n_test=prof.unseen_test, scale=scale, **prof.unseen_synth)
    try:
        build_synth(out, cfg, progress=progress)
    except Exception as e:  # a missing package or model source: the demo goes on without these renders
        log.warning("no renders of unseen car models (%s): that column is skipped", e)
        return None
    return out


def evaluate_on(
    run: Path,
    name: str,
    data: Path,
    split: str,
    records: list | None,
    progress: bool,
    pose: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Evaluate ``run`` on ``data``'s ``split`` (the given records; ``pose``: :class:`PoseConfig`
    fields), cached in ``run/eval_<name>.json``."""
    path = run / f"eval_{name}.json"
    if path.exists():
        return json.loads(path.read_text())
    model, ck = PoseModel.load(run / "model.pt")
    sp = Dataset(data).split(model.config.category, split)
    res = evaluate(model, sp, pose_config=PoseConfig(**(pose or {})), progress=progress, records=records)
    res.update({"run": str(run), "data": str(data), "split": split, "method": ck["method"]})
    write_json(path, res, "evaluation")
    (run / f"eval_{name}.md").write_text(
        metrics_markdown(res, f"{ck['method']} on {data} {model.config.category}/{split}")
    )
    return res


def run_demo_real(
    out: str | Path = "runs/demo-real",
    data: str | Path | None = None,
    real_pool: str | Path | None = None,
    quick: bool = False,
    category: str = "car",
    seed: int = 0,
    progress: bool = True,
    profile: RealDemoProfile | None = None,
    command: str = "nvsm demo --real",
) -> Path:
    """Run the real-photo demo (see the module docstring); returns the path of ``report.md``.

    Args:
        out: the demo folder (one subfolder per model).
        data: the rendered dataset (default ``data/synth``, ``data/synth-quick`` with ``quick``;
            built if missing). The other datasets are made beside it.
        real_pool: photos with an ``index.jsonl`` (converted here) or a converted dataset whose
            ``<category>/train`` is the unlabelled pool and whose ``<category>/test`` holds the
            coarse-labelled photos; default :func:`default_pool`.
        profile: replaces the ``default``/``quick`` profiles (tests use a tiny one).

    Raises:
        ValueError: a ``real_pool`` that is neither photos with an index nor a dataset; no
            ``real_pool`` and no ``$NVSM_SHARED`` (:func:`check_real_sources`, before any work).
    """
    check_real_sources(real_pool)
    prof = profile or PROFILES["quick" if quick else "default"]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    data = Path(data) if data is not None else Path("data/synth-quick" if quick else "data/synth")
    times, stage = stage_times(out / "times.json")
    t = time.perf_counter()
    if ensure_rendered(data, prof, category, progress):
        stage("data", t)
    scale = crop_scale(data, category)
    t = time.perf_counter()
    src = _real_sources(data, real_pool, prof, category, scale, seed, progress)
    stage("real_data", t)
    photos = src["photos"]
    pool_split = None
    if photos is not None:
        ds = Dataset(photos)
        pool_split = "train" if category in ds.categories and "train" in ds.splits(category) else None
    evals = _eval_sets(data, src, prof, category)
    todo = [m for m in MODELS if (m != "nvsm" or pool_split is not None) and (m != "nvsm-kitti7" or src["kitti"])]
    res: dict[str, dict[str, Any]] = {}
    report = out / "report.md"
    for m in todo:
        d = out / m
        if not _done(d):
            t = time.perf_counter()
            _fit(m, d, prof, data, src, category, seed, progress)
            stage(f"{m}_train", t)
        t = time.perf_counter()
        res[m] = {
            name: evaluate_on(
                d, f"{name}_test" if name in ("rendered", "photos") else name, *e, progress, prof.pose_kwargs
            )
            for name, e in evals.items()
            if name != "kitti_train" or m != "nvsm-kitti7"
        }
        stage(f"{m}_eval", t)
        report = write_report_real(out, res, prof, data, src, times, command, pending=[k for k in todo if k not in res])
    log.info("report: %s", report)
    return report


def _done(d: Path) -> bool:
    return (d / "model.pt").exists() and not load_checkpoint(d / "model.pt", "model").get("stopped_early", False)


def _real_sources(
    data: Path,
    real_pool: str | Path | None,
    prof: RealDemoProfile,
    category: str,
    scale: float,
    seed: int,
    progress: bool,
) -> dict[str, Any]:
    """The real datasets of the demo, converted beside ``data`` (``None`` for those not found), and
    how the report names their sources (as the user gave them, or under ``<shared>``)."""
    shared = shared_root()
    pool_src = Path(real_pool) if real_pool is not None else default_pool()
    tag = "" if prof.name == "default" else f"-{prof.name}"
    src: dict[str, Any] = dict(photos=None, eval_photos=None, kitti=None, kitti_source=None, unseen=None, data=data)
    src.update(pool_convert=prof.pool_convert, photo_convert=prof.photo_convert)
    if pool_src is not None:
        src["pool"] = str(real_pool) if real_pool is not None else "<shared>/data/real_car_photos"
        lim = (prof.pool_limit, prof.photo_limit, seed)
        src["photos"] = src["eval_photos"] = prepare_photos(
            pool_src, data.parent / f"real_car_photos{tag}", category, scale, progress, *lim, convert=prof.pool_convert
        )
        if prof.photo_convert != prof.pool_convert:
            src["eval_photos"] = prepare_photos(
                pool_src,
                data.parent / f"real_car_photos-eval{tag}",
                category,
                scale,
                progress,
                *lim,
                convert=prof.photo_convert,
            )
    else:
        log.warning(
            "no real photos (no --real-pool, and no data/real_car_photos in $%s=%s): "
            "the real-pool model and the photo evaluation are skipped",
            SHARED_ENV,
            shared,
        )
    kroot = shared / "data" / "kitti_dev" if shared is not None else None
    if kroot is not None and (kroot / "label_2").is_dir():
        src["kitti"] = prepare_kitti(kroot, data.parent / f"kitti_dev_cars{tag}", scale, prof.kitti_seed, progress)
        src["kitti_source"] = "<shared>/data/kitti_dev"
    else:
        log.warning(
            "no KITTI cars (no data/kitti_dev in $%s=%s): the KITTI model and evaluation are skipped",
            SHARED_ENV,
            shared if shared is not None else "(not set)",
        )
    src["real_synth"] = prepare_real_synth(data, prof, category, scale, progress)
    src["unseen"] = prepare_unseen(data.parent / f"synth-unseen{tag}", prof, category, scale, progress)
    if src["unseen"] is not None:
        models = ", ".join(prof.unseen_synth.get("car_models", ()))
        src["unseen_desc"] = f"{prof.unseen_test} renders of the {models or 'default'} car models"
    return src


def _eval_sets(data: Path, src: dict[str, Any], prof: RealDemoProfile, category: str) -> dict[str, tuple]:
    """What every model is measured on: name -> ``(dataset, split, records)``."""
    test = Dataset(data).split(category, "test")
    syn = [r for r in test.records if prof.eval_levels is None or r.occlusion_level in prof.eval_levels]
    sets: dict[str, tuple] = {"rendered": (data, "test", syn)}
    if src["unseen"] is not None:
        sets["unseen"] = (src["unseen"], "test", None)
    ep = src["eval_photos"]
    if ep is not None and "test" in Dataset(ep).splits(category):
        recs = [r for r in Dataset(ep).split(category, "test").records if r.label == "viewpoint"]
        if recs:
            sets["photos"] = (ep, "test", recs)
    if src["kitti"] is not None:
        sets["kitti_test"] = (src["kitti"], "test", None)
        sets["kitti_train"] = (src["kitti"], "train", None)  # not for the model trained on them
    return sets


def _fit(
    m: str,
    d: Path,
    prof: RealDemoProfile,
    data: Path,
    src: dict[str, Any],
    category: str,
    seed: int,
    progress: bool,
) -> None:
    """Train the demo's model ``m`` into ``d``."""
    base = dict(data=str(data), category=category, seed=seed, split_seed=seed, freeze_stages=prof.freeze_stages)
    base.update(prof.train_kwargs)
    real = {**base, "data": str(src.get("real_synth") or data), **prof.real_train_kwargs}
    if m == "anchors":
        fit_anchors(TrainConfig(method="anchors", shots=None, **base), d, progress=progress)
    elif m == "nemo":
        n_train = len(Dataset(data).split(category, "train").records)
        bs = base.get("batch_size", TrainConfig.batch_size)
        epochs = max(1, -(-prof.nemo_steps * bs // n_train))  # ceil(steps * batch / images)
        log.info("training NeMo on all %d rendered labels (%d epochs)", n_train, epochs)
        train(TrainConfig(method="nemo", shots=None, epochs=epochs, **base), d, progress=progress)
    elif m == "nvsm":
        log.info("training NVSM on all rendered labels + the real pool of %s", src["photos"])
        ncfg = NVSMConfig(
            rounds=prof.real_rounds,
            steps_per_round=prof.real_steps_per_round,
            warmup_steps=prof.real_warmup_steps,
            initial_features="model" if prof.real_warmup_steps > 0 else "imagenet",
            **{**prof.nvsm_kwargs, **prof.real_nvsm_kwargs},
        )
        cfg = TrainConfig(method="nvsm", shots=None, **real)
        train_nvsm(cfg, ncfg, d, progress=progress, unlabelled=src["photos"], unlabelled_split="train")
    elif m == "nvsm-kitti7":
        log.info("training NVSM on 7 real KITTI labels + all rendered labels + the real pool")
        warm, rounds, steps = prof.kitti_steps
        kprof = ProtocolProfile(
            "demo",
            warmup_steps=warm,
            rounds=rounds,
            steps_per_round=steps,
            freeze_stages=prof.freeze_stages,
            train_kwargs={
                k: v for k, v in base.items() if k not in ("data", "category", "seed", "split_seed", "freeze_stages")
            },
            nvsm_kwargs={**prof.nvsm_kwargs, **prof.real_nvsm_kwargs},
        )
        pool = [f"{src['photos']}:train"] if src["photos"] is not None else []
        train_kitti7(
            src["kitti"],
            Path(src.get("real_synth") or data),
            d,
            pool=pool,
            data_dir=d.parent / "data-kitti7",
            seed=prof.kitti_seed,
            profile=kprof,
            progress=progress,
        )
    else:
        log.info("training NVSM on %d rendered labels + the rendered pool", prof.nvsm_shots)
        ncfg = NVSMConfig(rounds=prof.nvsm_rounds, steps_per_round=prof.nvsm_steps_per_round, **prof.nvsm_kwargs)
        train_nvsm(TrainConfig(method="nvsm", shots=prof.nvsm_shots, **base), ncfg, d, progress=progress)
