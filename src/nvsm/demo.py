"""``nvsm demo``: NVSM against NeMo from the same few labels on the rendered car benchmark, end to end.

Stages (each skipped when its output exists, so an interrupted demo resumes where it stopped):

1. the data: reuse ``--data`` if it holds a dataset, else build the rendered benchmark there
   (``--quick``, and any profile but ``default``: a small car-only one, the profile's
   ``data_train`` and ``data_test`` images per occlusion level, 160 and 40 for ``quick``);
2. NeMo trained on the ``shots`` labelled images only (``nemo/``);
3. NVSM trained on the same labelled images plus the rest of the training split, unlabelled
   (``nvsm/``; its EM log and plot);
4. both evaluated on the test split (every occlusion level; ``--quick``: L0 only);
5. the analyses: matching quality (ImageNet vs NVSM-trained features), PCA of features and mesh
   features, overlays of predicted poses;
6. ``report.md``: the table, the EM plot, the matching plot and the overlays, with the machine,
   the settings and the time of every stage.

The profiles (``default``, ``quick``) are the experiments ``demo/default`` and ``demo/quick`` of
:mod:`nvsm.experiments` (:class:`~nvsm.experiments.demo.DemoProfile`); their two runs train and are
evaluated through the method registry (:meth:`nvsm.methods.Method.fit`, :meth:`nvsm.methods.Method.load`),
and ``config.yaml``, written before anything else, holds the profile and both runs' resolved settings.
The run's own settings (folder, data, shots, seed, device, category) are
:class:`~nvsm.configs.demo.DemoSettings`, whose defaults are ``nvsm demo``'s and :func:`run_demo`'s.

With ``device="cuda"`` (``nvsm demo --device cuda``) stages 2-4 run on the GPU (training,
feature extraction, pose estimation: :mod:`nvsm.devices`); the analyses of stage 5 run on the CPU.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

from nvsm.analysis import matching_quality, overlay_figure, pca_figure, plot_matching
from nvsm.configs.demo import DemoSettings, demo_data, demo_synth_config
from nvsm.data.format import Dataset
from nvsm.data.synth import build_synth
from nvsm.devices import check_device
from nvsm.evaluation import metrics_markdown
from nvsm.experiments import Run, write_experiment_config
from nvsm.experiments.demo import PROFILES, DemoProfile
from nvsm.io import load_checkpoint, machine, read_jsonl, write_json, write_text
from nvsm.model import PoseModel
from nvsm.report import provenance_lines, settings_lines, stage_times

__all__ = ["PROFILES", "DemoProfile", "DemoSettings", "demo_command", "demo_data", "run_demo", "write_report"]

log = logging.getLogger(__name__)


def _ensure_data(path: Path, prof: DemoProfile, category: str, progress: bool) -> dict[str, Any]:
    """Reuse the dataset at ``path`` or build what the profile asks for there
    (:func:`nvsm.configs.demo.demo_synth_config`: ``default``, the whole rendered benchmark; any other
    profile, a small set of the category).

    Raises:
        ValueError: ``path`` holds a dataset without the category.
    """
    if (path / "dataset.json").exists():
        ds = Dataset(path)
        if category not in ds.categories:
            raise ValueError(f"{path}: holds a dataset without {category!r} ({ds.categories}); pass another --data")
        log.info("reusing the dataset in %s", path)
        return {"built": False}
    cfg = demo_synth_config(prof.name, category, prof.data_train, prof.data_test)
    log.info("building the rendered benchmark in %s (%s)", path, ", ".join(cfg.categories))
    t = time.perf_counter()
    build_synth(path, cfg, progress=progress)
    return {"built": True, "seconds": time.perf_counter() - t}


def _eval(spec: Run, run: Path, data: Path, prof: DemoProfile, progress: bool, device: str = "cpu") -> dict[str, Any]:
    """``spec``'s model in ``run`` evaluated on the test split's levels of ``prof`` (through the
    method registry), cached in ``run/eval_test.json`` (and ``.md``)."""
    path = run / "eval_test.json"
    if path.exists():
        return json.loads(path.read_text())
    predictor = spec.load(run)
    category = spec.configs["train"].category
    split = Dataset(data).split(category, "test")
    recs = [r for r in split.records if prof.eval_levels is None or r.occlusion_level in prof.eval_levels]
    res = predictor.evaluate(split, device=device, progress=progress, records=recs, save=False).result
    res.update({"run": str(run), "data": str(data), "method": spec.method})
    write_json(path, res, "evaluation")
    write_text(run / "eval_test.md", metrics_markdown(res, f"{spec.method} on {data} {category}/test"), "report")
    return res


def run_demo(
    out: str | Path | None = None,
    data: str | Path | None = None,
    quick: bool | None = None,
    category: str | None = None,
    shots: int | None = None,
    seed: int | None = None,
    progress: bool = True,
    profile: DemoProfile | None = None,
    device: str | None = None,
) -> Path:
    """Run the demo (see the module docstring); returns the path of ``report.md``.

    The settings left ``None`` are :class:`~nvsm.configs.demo.DemoSettings`' defaults (``nvsm demo``'s;
    ``data``: the profile's :func:`~nvsm.configs.demo.demo_data`). ``profile`` replaces the
    ``default``/``quick`` profiles (tests use a tiny one); ``device`` is where the models train and are
    evaluated.

    Raises:
        ValueError: a bad setting or ``device`` (before any work), or a ``data`` folder without the category.
    """
    s = DemoSettings.given(out=out, data=data, quick=quick, category=category, shots=shots, seed=seed, device=device)
    return _run_demo(s, progress, profile)


def _run_demo(s: DemoSettings, progress: bool, profile: DemoProfile | None) -> Path:
    """:func:`run_demo` of the settings ``s``."""
    category, shots, seed, device = s.category, s.shots, s.seed, s.device
    check_device(device, "device")
    prof = profile or PROFILES[s.profile]  # the registry's demo/quick, demo/default
    out = s.out_dir
    out.mkdir(parents=True, exist_ok=True)
    data = s.data_dir(prof.name)
    times, stage = stage_times(out / "times.json")
    runs = prof.runs(data, category, shots, seed, device)  # the two runs, checked before anything trains
    context = dict(data=str(data), category=category, shots=shots, seed=seed, device=device)
    write_experiment_config(out, prof, {k: r.to_dict() for k, r in runs.items()}, **context)

    t = time.perf_counter()
    built = _ensure_data(data, prof, category, progress)
    if built["built"]:
        stage("data", t)

    res = _train_and_evaluate(runs, out, data, prof, progress, device, stage)
    split = Dataset(data).split(category, "test")
    test0 = [r for r in split.records if r.occlusion_level == 0]
    nvsm_model, _ = PoseModel.load(out / "nvsm" / "model.pt")
    nvsm_model.eval()
    if not (out / "matching.json").exists():
        t = time.perf_counter()
        _matching(out, nvsm_model, runs, split, test0, prof, shots, seed, progress)
        stage("matching", t)
    mq = json.loads((out / "matching.json").read_text())
    show = test0[:: max(1, len(test0) // 6)][:6]
    preds = {name: {p["id"]: p["pose"] for p in r["predictions"]} for name, r in res.items()}
    overlay_figure(split, show, preds, nvsm_model.mesh.ranges, nvsm_model.crop_camera, out / "overlays.png", cols=3)
    pca_figure(nvsm_model, split, show[:3], out / "pca.png")
    report = write_report(out, res, mq, prof, data, shots, times, s.command(None if profile is None else profile.name))
    log.info("report: %s", report)
    return report


def _train_and_evaluate(
    runs: dict[str, Run], out: Path, data: Path, prof: DemoProfile, progress: bool, device: str, stage
) -> dict[str, dict[str, Any]]:
    """Train the demo's runs not yet trained (``nemo``, then ``nvsm``; through the method registry)
    and evaluate both: ``{"NeMo": evaluation, "NVSM": evaluation}``."""
    nemo_dir, nvsm_dir = out / "nemo", out / "nvsm"
    shots = runs["nemo"].task.shots
    if not (nemo_dir / "model.pt").exists():
        t = time.perf_counter()
        log.info("training NeMo on %d labelled images (%d steps)", shots, prof.nemo_steps)
        runs["nemo"].fit(nemo_dir, progress=progress)
        stage("nemo_train", t)
    nvsm_done = (nvsm_dir / "model.pt").exists() and not load_checkpoint(nvsm_dir / "model.pt", "model").get(
        "stopped_early", False
    )
    if not nvsm_done:
        t = time.perf_counter()
        log.info("training NVSM on %d labelled + the unlabelled rest of the split", shots)
        runs["nvsm"].fit(nvsm_dir, progress=progress)
        stage("nvsm_train", t)
    t = time.perf_counter()
    fresh_eval = not ((nemo_dir / "eval_test.json").exists() and (nvsm_dir / "eval_test.json").exists())
    res = {
        "NeMo": _eval(runs["nemo"], nemo_dir, data, prof, progress, device),
        "NVSM": _eval(runs["nvsm"], nvsm_dir, data, prof, progress, device),
    }
    if fresh_eval:
        stage("eval", t)
    return res


def _matching(
    out: Path,
    nvsm_model: PoseModel,
    runs: dict[str, Run],
    split,
    test0: list,
    prof: DemoProfile,
    shots: int,
    seed: int,
    progress: bool,
) -> None:
    """``matching.json`` and ``matching.png``: the matching quality of ImageNet features (a fresh
    model's), NeMo's and NVSM's on the test split's L0 images."""
    fresh = PoseModel(nvsm_model.config, pretrained=runs["nvsm"].configs["train"].pretrained).eval()
    nemo_model, _ = PoseModel.load(out / "nemo" / "model.pt")
    nemo_model.eval()
    mq = matching_quality(
        {
            "ImageNet features": fresh.backbone.pretrained_features,
            f"NeMo, {shots} labels": nemo_model.features,
            f"NVSM, {shots} labels": nvsm_model.features,
        },
        split,
        nvsm_model.mesh,
        nvsm_model.crop_camera(),
        records=test0,
        n_anchors=prof.matching_anchors,
        seed=seed,
        progress=progress,
    )
    write_json(out / "matching.json", mq, "matching report")
    plot_matching(mq, out / "matching.png", f"Matching quality: {mq['n_anchors']} anchors, {mq['pool']} test L0 images")


def demo_command(
    out: str | Path | None = None,
    data: str | Path | None = None,
    quick: bool | None = None,
    category: str | None = None,
    shots: int | None = None,
    seed: int | None = None,
    profile: DemoProfile | None = None,
    device: str | None = None,
) -> str:
    """The ``nvsm demo`` command line with these settings (:meth:`nvsm.configs.demo.DemoSettings.command`:
    ``None`` and defaults left out); what only Python can pass (another category, a ``profile``) is
    named after it."""
    s = DemoSettings.given(out=out, data=data, quick=quick, category=category, shots=shots, seed=seed, device=device)
    return s.command(None if profile is None else profile.name)


def _acc(m: dict[str, Any]) -> str:
    return f"{100 * m['acc_pi_6']:.1f}"


def write_report(
    out: Path,
    res: dict[str, dict[str, Any]],
    mq: dict[str, Any],
    prof: DemoProfile,
    data: Path,
    shots: int,
    times: dict[str, float],
    command: str = "nvsm demo",
) -> Path:
    """``report.md`` from the evaluations, the EM log and the matching result (nothing typed in);
    it starts with ``command``, the data and this machine (:func:`nvsm.report.provenance_lines`)."""
    em = read_jsonl(out / "nvsm" / "em_log.jsonl")
    levels = list(next(iter(res.values()))["by_occlusion"])
    lines = [
        f"# nvsm demo ({prof.name} profile)",
        "",
        *provenance_lines(command, data, [machine()]),
        f"NVSM and NeMo trained from the same {shots} labelled car images of `{data}`; NVSM also uses the rest of the "
        "training split without labels. Evaluated on the test split (unseen car instances and backgrounds).",
        "",
        "| method | "
        + " | ".join(f"Acc@pi/6 {lv} (%)" for lv in levels)
        + " | Acc@pi/18 L0 (%) | median error L0 (deg) |",
        "|---|" + "---|" * (len(levels) + 2),
    ]
    for name, r in res.items():
        b = r["by_occlusion"]
        lines.append(
            f"| {name} | "
            + " | ".join(_acc(b[lv]) for lv in levels)
            + f" | {100 * b[levels[0]]['acc_pi_18']:.1f} | {b[levels[0]]['median_error_deg']:.1f} |"
        )
    gap = 100 * (
        res["NVSM"]["by_occlusion"][levels[0]]["acc_pi_6"] - res["NeMo"]["by_occlusion"][levels[0]]["acc_pi_6"]
    )
    lines += ["", f"NVSM - NeMo at {levels[0]}: **{gap:+.1f} points** of Acc@pi/6.", ""]
    lines += _em_lines(em)
    lines += _matching_lines(mq)
    lines += [
        "",
        "## Poses and features",
        "",
        "Test crops: ground truth (white), NeMo's and NVSM's predictions (red; the front face green):",
        "",
        "![overlays](overlays.png)",
        "",
        "PCA of NVSM's features and of its mesh features rendered at the true pose:",
        "",
        "![pca](pca.png)",
    ]
    lines += settings_lines("Machine and time", times, asdict(prof))
    path = write_text(out / "report.md", "\n".join(lines), "demo report")
    return path


def _em_lines(em: list[dict[str, Any]]) -> list[str]:
    """Markdown: NVSM's EM rounds (``em_log.jsonl`` rows) and the pseudo-labels' accuracy over them."""
    lines: list[str] = []
    accs = [row["pseudo_acc_pi_6"] for row in em if row.get("pseudo_acc_pi_6") is not None]
    lines += [
        "## EM rounds",
        "",
        "![EM](nvsm/em.png)",
        "",
        "| round | half-range (deg) | features | pseudo-labelled | within pi/6 (%) | median error (deg) | tau used |",
        "|---|---|---|---|---|---|---|",
    ]
    for row in em:
        acc = f"{100 * row['pseudo_acc_pi_6']:.1f}" if row.get("pseudo_acc_pi_6") is not None else "-"
        med = f"{row['pseudo_median_error_deg']:.1f}" if row.get("pseudo_median_error_deg") is not None else "-"
        lines.append(
            f"| {row['round']} | {row['range_deg']:.0f} | {row['features']} | {row['n_pseudo']} / {row['pool']} | "
            f"{acc} | {med} | {row['tau']:.2f} |"
        )
    if accs:
        n = sum(row["n_pseudo"] for row in em if row.get("pseudo_acc_pi_6") is not None)
        pooled = sum(
            row["pseudo_acc_pi_6"] * row["n_pseudo"] for row in em if row.get("pseudo_acc_pi_6") is not None
        ) / max(n, 1)
        lines += [
            "",
            f"Pseudo-label accuracy over the rounds: {100 * min(accs):.1f}% (worst round) to {100 * max(accs):.1f}% "
            "(best), "
            f"{100 * pooled:.1f}% over all pseudo-labels.",
        ]
    return lines


def _matching_lines(mq: dict[str, Any]) -> list[str]:
    """Markdown: the matching quality curves (``matching.json``)."""
    lines: list[str] = []
    lines += [
        "",
        "## Matching quality",
        "",
        "![matching](matching.png)",
        "",
        f"Rotation error (deg) of the top-{mq['top']} retrieved images against the azimuth offset of the "
        "synthesized view, mean and median over "
        f"{mq['n_anchors']} anchors and their retrievals, pool {mq['pool']} test L0 images (the mean is dominated "
        "by front/back confusions):",
        "",
        "| features | " + " | ".join(f"{o:+.0f}" for o in mq["offsets_deg"]) + " |",
        "|---|" + "---|" * len(mq["offsets_deg"]),
    ]
    for name, ys in mq["curves"].items():
        lines.append(f"| {name}, mean | " + " | ".join(f"{y:.0f}" for y in ys) + " |")
    for name, ys in mq.get("median_curves", {}).items():
        lines.append(f"| {name}, median | " + " | ".join(f"{y:.0f}" for y in ys) + " |")
    return lines
