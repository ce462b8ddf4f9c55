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

The profiles are the experiments ``demo-real/default`` and ``demo-real/quick`` of :mod:`nvsm.experiments`
(:class:`~nvsm.experiments.demo_real.RealDemoProfile`); every model is a run of the method registry
(:meth:`RealDemoProfile.runs <nvsm.experiments.demo_real.RealDemoProfile.runs>`), trained with
:meth:`nvsm.methods.Method.fit` and evaluated through :meth:`nvsm.methods.Method.load`. ``config.yaml``
is written first (the profile and the command's settings), then again with every run's resolved
settings once the data are there, before any model trains.

Only the ``nvsm-kitti7`` model uses real labels (7 KITTI training cars); the web photos' labels and
the held-out KITTI cars only score the finished models.
"""

from __future__ import annotations

import json
import logging
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from nvsm.configs.demo import DemoSettings, demo_data, demo_synth_config
from nvsm.data.format import Dataset
from nvsm.data.kitti import convert_kitti
from nvsm.data.photos import convert_photos
from nvsm.data.synth import SynthConfig, build_synth
from nvsm.demo_real_report import LABELS, convert_description, em_rounds_lines, write_report_real
from nvsm.evaluation import metrics_markdown
from nvsm.experiments import Run, write_experiment_config
from nvsm.experiments.demo_real import MODELS, PROFILES, WEB_ASPECT, WEB_FILL, RealDemoProfile
from nvsm.io import load_checkpoint, write_json, write_text
from nvsm.kitti_protocol import ensure_protocol_data, kitti_scores
from nvsm.report import stage_times

__all__ = [
    "LABELS",
    "MODELS",
    "PROFILES",
    "SHARED_ENV",
    "RealDemoProfile",
    "WEB_ASPECT",
    "WEB_FILL",
    "check_real_sources",
    "convert_description",
    "demo_data",
    "em_rounds_lines",
    "run_demo_real",
    "shared_root",
    "write_report_real",
]

log = logging.getLogger(__name__)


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
    """Reuse the rendered dataset at ``path`` or build what the profile asks for there
    (:func:`nvsm.configs.demo.demo_synth_config`: ``default``, ``nvsm data synth``'s default benchmark;
    other profiles, a small one of the category only). Returns whether it was built.

    Raises:
        ValueError: ``path`` holds a dataset without the category.
    """
    if (path / "dataset.json").exists():
        if category not in Dataset(path).categories:
            raise ValueError(f"{path}: holds a dataset without {category!r}; pass another --data")
        return False
    cfg = demo_synth_config(prof.name, category, prof.data_train, prof.data_test)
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
    spec: Run,
    name: str,
    data: Path,
    split: str,
    records: list | None,
    progress: bool,
    prof: RealDemoProfile,
) -> dict[str, Any]:
    """Evaluate ``spec``'s model in ``run`` (through the method registry) on ``data``'s ``split``
    (the given records; the profile's pose settings), cached in ``run/eval_<name>.json`` (and ``.md``)."""
    path = run / f"eval_{name}.json"
    if path.exists():
        return json.loads(path.read_text())
    category = spec.configs["train"].category
    sp = Dataset(data).split(category, split)
    ev = spec.load(run).evaluate(sp, progress=progress, records=records, pose_config=prof.pose_config(), save=False)
    res = ev.result
    res.update({"run": str(run), "data": str(data), "split": split, "method": spec.method})
    write_json(path, res, "evaluation")
    (run / f"eval_{name}.md").write_text(metrics_markdown(res, f"{spec.method} on {data} {category}/{split}"))
    return res


def run_demo_real(
    out: str | Path | None = None,
    data: str | Path | None = None,
    real_pool: str | Path | None = None,
    quick: bool | None = None,
    category: str | None = None,
    seed: int | None = None,
    progress: bool = True,
    profile: RealDemoProfile | None = None,
    command: str | None = None,
) -> Path:
    """Run the real-photo demo (see the module docstring); returns the path of ``report.md``.

    The settings left ``None`` are :class:`~nvsm.configs.demo.DemoSettings`' defaults (``nvsm demo
    --real``'s).

    Args:
        out: the demo folder (one subfolder per model; default ``runs/demo-real``).
        data: the rendered dataset (default :func:`nvsm.configs.demo.demo_data` of the profile:
            ``data/synth``, ``data/synth-real-quick`` with ``quick``, a set of its own; built if
            missing). The other datasets are made beside it.
        real_pool: photos with an ``index.jsonl`` (converted here) or a converted dataset whose
            ``<category>/train`` is the unlabelled pool and whose ``<category>/test`` holds the
            coarse-labelled photos; default :func:`default_pool`.
        profile: replaces the ``default``/``quick`` profiles (the registry's ``demo-real/default``
            and ``demo-real/quick``; tests use a tiny one).
        command: the command line the report names (default: that of these settings,
            :meth:`DemoSettings.command <nvsm.configs.demo.DemoSettings.command>`).

    Raises:
        ValueError: a bad setting; a ``real_pool`` that is neither photos with an index nor a dataset;
            no ``real_pool`` and no ``$NVSM_SHARED`` (:func:`check_real_sources`, before any work).
    """
    given = dict(out=out, data=data, real_pool=real_pool, quick=quick, category=category, seed=seed)
    s = DemoSettings.given(real=True, **given)
    command = command if command is not None else s.command(None if profile is None else profile.name)
    return _run_demo_real(s, progress, profile, command)


def _run_demo_real(s: DemoSettings, progress: bool, profile: RealDemoProfile | None, command: str) -> Path:
    """:func:`run_demo_real` of the settings ``s``."""
    category, seed, real_pool = s.category, s.seed, s.real_pool
    check_real_sources(real_pool)
    prof = profile or PROFILES[s.profile]
    out = s.out_dir
    out.mkdir(parents=True, exist_ok=True)
    data = s.data_dir(prof.name)
    context = dict(
        data=str(data), real_pool=None if real_pool is None else str(real_pool), category=category, seed=seed
    )
    write_experiment_config(out, prof, **context)  # the runs' settings are added once the data are there
    times, stage = stage_times(out / "times.json")
    t = time.perf_counter()
    if ensure_rendered(data, prof, category, progress):
        stage("data", t)
    scale = crop_scale(data, category)
    t = time.perf_counter()
    src = _real_sources(data, real_pool, prof, category, scale, seed, progress)
    stage("real_data", t)
    src["kitti7_data"] = out / "data-kitti7" if src["kitti"] is not None else None
    runs = prof.runs(
        data, category, seed, real_synth=src["real_synth"], pool=_pool(src, category), kitti7_data=src["kitti7_data"]
    )
    write_experiment_config(out, prof, {k: r.to_dict() for k, r in runs.items()}, **context)
    evals = _eval_sets(data, src, prof, category)
    todo = [m for m in MODELS if m in runs]
    res: dict[str, dict[str, Any]] = {}
    report = out / "report.md"
    for m in todo:
        d = out / m
        if not _done(d):
            t = time.perf_counter()
            _fit(runs[m], d, prof, data, src, progress)
            stage(f"{m}_train", t)
        t = time.perf_counter()
        res[m] = {
            name: evaluate_on(
                d, runs[m], f"{name}_test" if name in ("rendered", "photos") else name, *e, progress, prof
            )
            for name, e in evals.items()
            if name != "kitti_train" or m != "nvsm-kitti7"
        }
        stage(f"{m}_eval", t)
        report = write_report_real(out, res, prof, data, src, times, command, pending=[k for k in todo if k not in res])
    log.info("report: %s", report)
    return report


def _fit(spec: Run, d: Path, prof: RealDemoProfile, data: Path, src: dict[str, Any], progress: bool) -> None:
    """Train the demo's run ``spec`` into ``d`` through the method registry; ``nvsm-kitti7`` first
    makes its protocol dataset (7 real KITTI labels + every rendered label; pool: the other KITTI
    training cars and the real photos) and is then scored on the held-out cars (``eval_test.json``)."""
    log.info("training %s (%s)", spec.folder, LABELS[spec.folder].format(shots=prof.nvsm_shots))
    if spec.folder == "nvsm-kitti7":
        pool = [f"{src['photos']}:train"] if src["photos"] is not None else []
        rendered = Path(src.get("real_synth") or data)
        ensure_protocol_data(src["kitti"], src["kitti7_data"], 7, prof.kitti_seed, [rendered], pool, progress)
    spec.fit(d, progress=progress)
    if spec.folder == "nvsm-kitti7" and not (d / "eval_test.json").exists():
        kdata = Path(src["kitti7_data"])
        ev = spec.load(d).evaluate(Dataset(kdata).split("car", "test"), progress=progress, save=False)
        res = ev.result
        res.update({"run": str(d), "data": str(kdata), "split": "test", "method": spec.method})
        res["kitti_scores"] = kitti_scores(res)
        write_json(d / "eval_test.json", res, "evaluation")
        write_text(d / "eval_test.md", metrics_markdown(res, f"{spec.method} on {kdata} test"), "evaluation")


def _pool(src: dict[str, Any], category: str) -> Path | None:
    """The real photos as the unlabelled pool (their ``<category>/train``), ``None`` without one."""
    photos = src["photos"]
    if photos is None:
        return None
    ds = Dataset(photos)
    return photos if category in ds.categories and "train" in ds.splits(category) else None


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
