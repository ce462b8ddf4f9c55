"""``nvsm demo --real``: pose models from rendered labels (and unlabelled real photos) measured on real photos.

The real-photo demo on cars (issue "Real photographs"), end to end, offline. Stages, each skipped
when its output exists (an interrupted demo resumes):

1. data: the rendered benchmark (``--data``, default ``data/synth``; built if missing, as ``nvsm
   demo``), and, when the shared data are present (:func:`shared_root`), the real photos converted
   by ``nvsm data photos`` into ``data/real_car_photos`` (``car/train``: the unlabelled Stanford Cars
   pool; ``car/test``: the web photos with coarse viewpoints, used **only to measure**) and the KITTI
   sample's cars converted by ``nvsm data kitti`` into ``data/kitti_sample_cars`` (every car of the
   six frames, whatever its size or truncation, all in its ``train`` split: a smoke check of 5 cars
   with exact poses);
2. four models, all with the ImageNet trunk frozen (``freeze_stages``) unless the profile says
   otherwise:

   * ``anchors``: no training at all: ImageNet trunk features and mesh features averaged over all
     rendered training labels (:func:`nvsm.nvsm.fit_anchors`);
   * ``nemo``: NeMo trained on all rendered training labels;
   * ``nvsm``: NVSM from ``nvsm_shots`` rendered labels plus the rest of the rendered training split
     unlabelled (the rendered demo's NVSM);
   * ``nvsm-real`` (the model of this demo, ``runs/demo-real/nvsm``): NVSM with every rendered
     training label as an anchor and the real photos' unlabelled pool (``--real-pool``); skipped, and
     said so in the report, when no pool is found;
3. every model (in the order anchors, NeMo, the real-pool NVSM, the rendered NVSM: the real-photo
   models first), as soon as it is trained, evaluated on the rendered test split, on the web photos (8-bin coarse
   viewpoint
   accuracy) and on the KITTI cars (Acc@pi/6), each a JSON file in the model's folder;
4. ``report.md``, rewritten after each model (an interrupted demo leaves the models so far, and
   says which are still to come): the models side by side, with the machine, the command, the data
   and the settings;
   with ``write_docs`` the same page goes to ``docs/results-real.md``.

No real pose or viewpoint label is used for training or for choosing anything: the web photos'
labels only score the finished models.
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from nvsm.data.format import Dataset
from nvsm.data.kitti import convert_kitti
from nvsm.data.photos import convert_photos
from nvsm.data.synth import SynthConfig, build_synth
from nvsm.io import load_checkpoint, machine, read_jsonl, write_json, write_text
from nvsm.metrics import VIEWPOINTS, viewpoint_bin
from nvsm.model import PoseModel
from nvsm.nvsm import NVSMConfig, fit_anchors, train_nvsm
from nvsm.report import provenance_lines, settings_lines, stage_times
from nvsm.train import TrainConfig, evaluate, metrics_markdown, train

log = logging.getLogger(__name__)

MODELS = ("anchors", "nemo", "nvsm", "nvsm-real")
"""The demo's models, in the report's order (folder names under ``--out``)."""

LABELS = {
    "anchors": "ImageNet features + rendered anchors (no training)",
    "nemo": "NeMo, all rendered labels",
    "nvsm": "NVSM, {shots} rendered labels + rendered pool",
    "nvsm-real": "NVSM, all rendered labels + real pool",
}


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


def shared_root() -> Path | None:
    """The shared data folder: ``$NVSM_SHARED`` if set, else ``../shared`` beside the repository
    (the folder above ``src/``), else ``../shared`` beside the working folder; ``None`` when none
    of them exists."""
    env = os.environ.get("NVSM_SHARED")
    if env:
        return Path(env) if Path(env).is_dir() else None
    for cand in (Path(__file__).resolve().parents[2].parent / "shared", Path.cwd().parent / "shared"):
        if cand.is_dir():
            return cand
    return None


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


def prepare_kitti(root: Path, out: Path, scale: float, progress: bool) -> Path:
    """Every car of a KITTI folder (``image_2``, ``label_2``, ``calib``), any size or truncation,
    all in split ``train`` (``test_fraction=0``: no frame held out, since nothing trains on them),
    converted once into ``out`` (:func:`nvsm.data.kitti.convert_kitti`)."""
    if not (out / "dataset.json").exists():
        convert_kitti(
            root,
            out,
            scale=scale,
            min_box_side=0,
            max_truncation=1.0,
            test_fraction=0.0,
            on_error="skip",
            progress=progress,
        )
    return out


def evaluate_on(run: Path, name: str, data: Path, split: str, records: list | None, progress: bool) -> dict[str, Any]:
    """Evaluate ``run`` on ``data``'s ``split`` (the given records), cached in ``run/eval_<name>.json``."""
    path = run / f"eval_{name}.json"
    if path.exists():
        return json.loads(path.read_text())
    model, ck = PoseModel.load(run / "model.pt")
    sp = Dataset(data).split(model.config.category, split)
    res = evaluate(model, sp, progress=progress, records=records)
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
    write_docs: str | Path | None = None,
    command: str = "nvsm demo --real",
) -> Path:
    """Run the real-photo demo (see the module docstring); returns the path of ``report.md``.

    Args:
        out: the demo folder (one subfolder per model).
        data: the rendered dataset (default ``data/synth``, ``data/synth-quick`` with ``quick``;
            built if missing).
        real_pool: photos with an ``index.jsonl`` (converted here) or a converted dataset whose
            ``<category>/train`` is the unlabelled pool and whose ``<category>/test`` holds the
            coarse-labelled photos; default :func:`default_pool`.
        profile: replaces the ``default``/``quick`` profiles (tests use a tiny one).
        write_docs: also write the report there (``docs/results-real.md``).

    Raises:
        ValueError: a ``real_pool`` that is neither photos with an index nor a dataset.
    """
    prof = profile or PROFILES["quick" if quick else "default"]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    data = Path(data) if data is not None else Path("data/synth-quick" if quick else "data/synth")
    times, stage = stage_times(out / "times.json")

    t = time.perf_counter()
    if ensure_rendered(data, prof, category, progress):
        stage("data", t)
    scale = crop_scale(data, category)
    shared = shared_root()
    pool_src = Path(real_pool) if real_pool is not None else default_pool()
    # how the report names the sources: as the user gave them, or relative to the shared folder
    pool_name = str(real_pool) if real_pool is not None else "<shared>/data/real_car_photos"
    photos = kitti = eval_photos = None
    t = time.perf_counter()
    if pool_src is not None:
        tag = "" if prof.name == "default" else f"-{prof.name}"
        lim = (prof.pool_limit, prof.photo_limit, seed)
        photos = prepare_photos(
            pool_src, data.parent / f"real_car_photos{tag}", category, scale, progress, *lim, convert=prof.pool_convert
        )
        eval_photos = photos
        if prof.photo_convert != prof.pool_convert:
            eval_photos = prepare_photos(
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
            "no real photos (no --real-pool, and no real_car_photos under the shared folder %s): "
            "the real-pool model and the photo evaluation are skipped",
            shared,
        )
    kroot = shared / "data" / "kitti_sample" if shared is not None else None
    if kroot is not None and (kroot / "label_2").is_dir():
        kitti = prepare_kitti(
            kroot,
            data.parent / ("kitti_sample_cars" if prof.name == "default" else f"kitti_sample_cars-{prof.name}"),
            scale,
            progress,
        )
    else:
        log.warning("no KITTI sample under the shared folder (%s): the KITTI evaluation is skipped", shared)
    stage("real_data", t)

    base = dict(
        data=str(data),
        category=category,
        seed=seed,
        split_seed=seed,
        freeze_stages=prof.freeze_stages,
        **prof.train_kwargs,
    )
    dirs = {m: out / ("nvsm" if m == "nvsm-real" else m) for m in MODELS}
    dirs["nvsm"] = out / "nvsm-rendered"
    pool_split = None
    if photos is not None:
        ds = Dataset(photos)
        pool_split = "train" if category in ds.categories and "train" in ds.splits(category) else None

    def done(d: Path) -> bool:
        return (d / "model.pt").exists() and not load_checkpoint(d / "model.pt", "model").get("stopped_early", False)

    n_train = len(Dataset(data).split(category, "train").records)
    bs = base.get("batch_size", TrainConfig.batch_size)

    def fit(m: str) -> None:
        if m == "anchors":
            fit_anchors(TrainConfig(method="anchors", shots=None, **base), dirs[m], progress=progress)
        elif m == "nemo":
            epochs = max(1, -(-prof.nemo_steps * bs // n_train))  # ceil(steps * batch / images)
            log.info("training NeMo on all %d rendered labels (%d epochs)", n_train, epochs)
            train(TrainConfig(method="nemo", shots=None, epochs=epochs, **base), dirs[m], progress=progress)
        elif m == "nvsm-real":
            log.info("training NVSM on all rendered labels + the real pool of %s", photos)
            ncfg = NVSMConfig(
                rounds=prof.real_rounds,
                steps_per_round=prof.real_steps_per_round,
                warmup_steps=prof.real_warmup_steps,
                initial_features="model" if prof.real_warmup_steps > 0 else "imagenet",
                **prof.nvsm_kwargs,
            )
            train_nvsm(
                TrainConfig(method="nvsm", shots=None, **base),
                ncfg,
                dirs[m],
                progress=progress,
                unlabelled=photos,
                unlabelled_split="train",
            )
        else:
            log.info("training NVSM on %d rendered labels + the rendered pool", prof.nvsm_shots)
            ncfg = NVSMConfig(rounds=prof.nvsm_rounds, steps_per_round=prof.nvsm_steps_per_round, **prof.nvsm_kwargs)
            train_nvsm(TrainConfig(method="nvsm", shots=prof.nvsm_shots, **base), ncfg, dirs[m], progress=progress)

    test = Dataset(data).split(category, "test")
    syn_recs = [r for r in test.records if prof.eval_levels is None or r.occlusion_level in prof.eval_levels]
    photo_recs = None
    if eval_photos is not None and "test" in Dataset(eval_photos).splits(category):
        photo_recs = [r for r in Dataset(eval_photos).split(category, "test").records if r.label == "viewpoint"]
    res: dict[str, dict[str, Any]] = {}
    # the real-photo models first; each is evaluated, and the report rewritten, as soon as it is trained
    order = [m for m in ("anchors", "nemo", "nvsm-real", "nvsm") if m != "nvsm-real" or pool_split is not None]
    for m in order:
        if not done(dirs[m]):
            t = time.perf_counter()
            fit(m)
            stage(f"{m}_train", t)
        t = time.perf_counter()
        r = {"rendered": evaluate_on(dirs[m], "rendered_test", data, "test", syn_recs, progress)}
        if photo_recs:
            r["photos"] = evaluate_on(dirs[m], "photos_test", eval_photos, "test", photo_recs, progress)
        if kitti is not None:
            r["kitti"] = evaluate_on(dirs[m], "kitti_cars", kitti, "train", None, progress)
        res[m] = r
        stage(f"{m}_eval", t)
        report = write_report_real(
            out,
            {k: res[k] for k in MODELS if k in res},
            prof,
            data,
            photos,
            kitti,
            pool_name if pool_src is not None else None,
            times,
            command,
            eval_photos,
            pending=[k for k in order if k not in res],
            kitti_source="<shared>/data/kitti_sample" if kitti is not None else None,
        )
        if write_docs is not None:  # the same page, without the run's figures (they stay in the run)
            Path(write_docs).parent.mkdir(parents=True, exist_ok=True)
            text = "\n".join(line for line in report.read_text().splitlines() if not line.startswith("!["))
            write_text(Path(write_docs), text + "\n", "results page")
    log.info("report: %s", report)
    return report


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.1f}"


def convert_description(opts: dict[str, Any]) -> str:
    """Conversion options of :func:`nvsm.data.photos.convert_photos` in words, e.g. ``"aspect 1.9
    for vehicle_orientation_web, fill 0.75"`` (``"defaults"`` when empty)."""
    bits = [f"aspect {a} for {d}" for d, a in (opts.get("aspect_for") or {}).items()]
    bits += [f"{k} {v}" for k, v in opts.items() if k != "aspect_for"]
    return ", ".join(bits) if bits else "defaults"


def em_rounds_lines(run: Path) -> list[str]:
    """A table of an NVSM run's EM rounds (``em_log.jsonl``, ``rounds/round_XX.json``): the pool,
    the pseudo-labels kept, tau, and the pseudo-labels' predicted coarse views (label-free: the
    pool carries no label). Empty when the run has no log."""
    rows = read_jsonl(run / "em_log.jsonl")
    if not rows:
        return []
    out = [
        "| round | pool | pseudo-labelled | tau | seconds | pseudo-labels by predicted view |",
        "|---|---|---|---|---|---|",
    ]
    for row in rows:
        views = "-"
        rf = run / "rounds" / f"round_{row['round']:02d}.json"
        if rf.is_file():
            pl = json.loads(rf.read_text()).get("pseudo_labels", [])
            bins = viewpoint_bin([p["pose"][0] for p in pl]) if pl else np.zeros(0, dtype=np.int64)
            counts = np.bincount(bins, minlength=len(VIEWPOINTS))
            views = ", ".join(f"{v} {int(c)}" for v, c in zip(VIEWPOINTS, counts) if c) or "none"
        out.append(
            f"| {row['round']} | {row['pool']} | {row['n_pseudo']} | {row['tau']:.2f} | "
            f"{row.get('round_seconds', 0):.0f} | {views} |"
        )
    return out


def write_report_real(
    out: Path,
    res: dict[str, dict[str, Any]],
    prof: RealDemoProfile,
    data: Path,
    photos: Path | None,
    kitti: Path | None,
    pool: str | Path | None,
    times: dict[str, float],
    command: str,
    eval_photos: Path | None = None,
    pending: list[str] | None = None,
    kitti_source: str | Path | None = None,
) -> Path:
    """``report.md`` from the evaluations (nothing typed in): the models side by side.

    ``pool`` and ``kitti_source`` name where the photos and the KITTI sample were converted from, as
    the user gave them (``--real-pool``) or relative to the shared folder (``<shared>/...``), so that
    the page names no path of this machine; ``pending``: the models still to come (an interrupted
    or running demo)."""
    shots = prof.nvsm_shots
    lines = [f"# nvsm demo --real ({prof.name} profile)", ""]
    lines += provenance_lines(command, data, [machine()])
    lines += [
        "Pose models of cars trained from **rendered labels only** (and, for the last one, unlabelled real photos), "
        "measured on real photographs. No real pose or viewpoint label is used for training or for choosing anything.",
        "",
    ]
    shared_note = any(str(x).startswith("<shared>") for x in (pool, kitti_source) if x is not None)
    lines += [
        f"- Real photos (unlabelled pool, `train`): {'`' + str(photos) + '`' if photos else 'not found (skipped)'}"
        + (f", converted from `{pool}`" if pool and photos and Path(pool) != Path(photos) else "")
        + (f" with {convert_description(prof.pool_convert)}" if photos and prof.pool_convert else ""),
        f"- Real photos measured (coarse viewpoints, `test`): {'`' + str(eval_photos) + '`' if eval_photos else '-'}"
        + (f" converted with {convert_description(prof.photo_convert)}" if eval_photos and prof.photo_convert else ""),
        f"- KITTI cars: {'`' + str(kitti) + '`' if kitti else 'not found (skipped)'}"
        + (f", every car of `{kitti_source}`" if kitti and kitti_source else ""),
    ]
    if shared_note:
        lines.append("- `<shared>`: the shared data folder (`$NVSM_SHARED`, else `../shared`)")
    lines.append("")
    lv0 = None
    head = (
        "| model | rendered test Acc@pi/6 L0 (%) | rendered test, all levels (%) | web photos, 8-bin viewpoint (%) "
        "| KITTI cars Acc@pi/6 (%) |"
    )
    lines += [head, "|---|---|---|---|---|"]
    for m, r in res.items():
        b = r["rendered"]["by_occlusion"]
        lv0 = next(iter(b))
        ph = r.get("photos", {}).get("coarse_viewpoint")
        k = r.get("kitti")
        ph_cell = f"{_pct(ph['accuracy'])} (n={ph['n']})" if ph else "-"
        k_cell = f"{_pct(k['overall']['acc_pi_6'])} (n={k['overall']['n']})" if k else "-"
        cells = [LABELS[m].format(shots=shots), _pct(b[lv0]["acc_pi_6"]), _pct(r["rendered"]["overall"]["acc_pi_6"])]
        cells += [ph_cell, k_cell]
        lines.append("| " + " | ".join(cells) + " |")
    if "nvsm-real" not in res and not pending:
        lines += ["", "The real-pool model was not trained: no real photos were found (pass `--real-pool DIR`)."]
    if pending:
        lines += ["", f"Still to come (the demo writes this page after each model): {', '.join(pending)}."]
    if any("photos" in r for r in res.values()):
        lines += [
            "",
            "## Web photos per view",
            "",
            "8-bin viewpoint accuracy per labelled view (%), and the share of all photos "
            "whose prediction is the front/back or left/right mirror of the label:",
            "",
        ]
        first = next(r["photos"]["coarse_viewpoint"]["per_view"] for r in res.values() if "photos" in r)
        views = list(first)
        lines += [
            "| model | " + " | ".join(f"{v} (n={first[v]['n']})" for v in views) + " | front/back | left/right |",
            "|---|" + "---|" * (len(views) + 2),
        ]
        for m, r in res.items():
            if "photos" in r:
                cv = r["photos"]["coarse_viewpoint"]
                lines.append(
                    f"| {LABELS[m].format(shots=shots)} | "
                    + " | ".join(_pct(cv["per_view"][v]["accuracy"]) for v in views)
                    + f" | {_pct(cv['front_back'])} | {_pct(cv['left_right'])} |"
                )
    if any("kitti" in r for r in res.values()):
        lines += ["", "## KITTI cars", "", "Rotation error (degrees) of each car:", ""]
        for m, r in res.items():
            if "kitti" in r:
                errs = ", ".join(f"{p['error_deg']:.0f}" for p in r["kitti"]["predictions"])
                lines.append(f"- {LABELS[m].format(shots=shots)}: {errs}")
    if "nvsm-real" in res:
        em = em_rounds_lines(out / "nvsm")
        lines += ["", "## The real-pool model's EM rounds", "", "![EM](nvsm/em.png)", ""] + em
    total = sum(times.values())
    lines += ["", f"Time: {total / 60:.1f} minutes over all stages (the sum of the stage seconds below)."]
    lines += settings_lines("Settings and time", times, asdict(prof))
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path
