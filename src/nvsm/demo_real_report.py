"""The report of ``nvsm demo --real`` (``report.md``), written from the evaluations alone.

Every figure comes from an evaluation JSON of :func:`nvsm.train.evaluate` (``eval_*.json`` in the
model folders); nothing is typed in. The KITTI figures are
:func:`nvsm.kitti_protocol.kitti_scores` of the held-out cars (Acc@pi/6 at KITTI occlusion 0 and
over all levels, the median rotation error, the share read the wrong way round: error above 150
degrees), each with its binomial standard error.
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from nvsm.data.format import Dataset
from nvsm.io import machine, read_jsonl
from nvsm.kitti_protocol import kitti_scores
from nvsm.metrics import VIEWPOINTS, viewpoint_bin
from nvsm.report import provenance_lines, settings_lines

__all__ = ["convert_description", "em_rounds_lines", "write_report_real"]

LABELS = {
    "anchors": "ImageNet features + rendered anchors (no training)",
    "nemo": "NeMo, all rendered labels",
    "nvsm-rendered": "NVSM, {shots} rendered labels + rendered pool",
    "nvsm": "NVSM, all rendered labels + real pool (no real label)",
    "nvsm-kitti7": "NVSM, 7 real KITTI labels + rendered labels + real pool",
}
"""The report's name of each model (folder) of the demo."""


def _pct(x: float | None) -> str:
    return "-" if x is None or x != x else f"{100 * x:.1f}"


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


def _kitti_cells(res: dict[str, Any] | None) -> list[str]:
    """Acc@pi/6 at occlusion 0, over all levels, the median error and the wrong-way share of a KITTI
    evaluation, as table cells (``-`` without one)."""
    if res is None:
        return ["-"] * 4
    s = kitti_scores(res)
    return [
        f"{_pct(s['acc_pi_6_l0'])} ± {_pct(s['se_l0'])} (n={s['n_l0']})",
        f"{_pct(s['acc_pi_6_all'])} (n={s['n']})",
        f"{s['median_deg']:.1f}",
        _pct(s["wrong_way"]),
    ]


def _joined(a: dict[str, Any] | None, b: dict[str, Any] | None) -> dict[str, Any] | None:
    """Two KITTI evaluations (the held-out and the training cars) as one set of predictions."""
    if a is None or b is None:
        return None
    return {"predictions": list(a["predictions"]) + list(b["predictions"])}


def _source_lines(src: dict[str, Any]) -> list[str]:
    """Where the real data came from (names as the user gave them, or under ``<shared>``)."""
    photos, eval_photos, kitti = src.get("photos"), src.get("eval_photos"), src.get("kitti")
    pool = src.get("pool")
    lines = [
        f"- Real photos (unlabelled pool, `train`): {'`' + str(photos) + '`' if photos else 'not found (skipped)'}"
        + (f", converted from `{pool}`" if pool and photos and Path(pool) != Path(photos) else "")
        + (f" with {convert_description(src['pool_convert'])}" if photos and src.get("pool_convert") else ""),
        f"- Real photos measured (coarse viewpoints, `test`): {'`' + str(eval_photos) + '`' if eval_photos else '-'}"
        + (
            f" converted with {convert_description(src['photo_convert'])}"
            if eval_photos and src.get("photo_convert")
            else ""
        ),
        f"- KITTI cars: {'`' + str(kitti) + '`' if kitti else 'not found (skipped)'}"
        + (
            f", the cars of `{src['kitti_source']}` kept by `nvsm data kitti --min-box-side 40 --max-truncation 0.3`, "
            "split by frame into `train` (the protocol's labelled cars and pool) and `test` (held out)"
            if kitti and src.get("kitti_source")
            else ""
        ),
        "- Renders of unseen car models: "
        + (f"`{src['unseen']}`" if src.get("unseen") else "not built (skipped)")
        + (f" ({src['unseen_desc']}; no model trains on them)" if src.get("unseen") and src.get("unseen_desc") else ""),
    ]
    rs = src.get("real_synth")
    if rs is not None and str(rs) != str(src.get("data")):
        models = Dataset(rs).meta.get("generator", {}).get("config", {}).get("car_models", [])
        names = ", ".join("<shared>/data/car_models" if str(m).startswith("folder:") else str(m) for m in models)
        lines.append(f"- Rendered labels of the two models meant for real photos: `{rs}` (car models: {names or '-'})")
    if any(str(x).startswith("<shared>") for x in (pool, src.get("kitti_source")) if x is not None):
        lines.append("- `<shared>`: the shared data folder (`$NVSM_SHARED`)")
    return lines


def _main_table(res: dict[str, dict[str, Any]], shots: int) -> list[str]:
    head = (
        "| model | rendered test L0 | rendered, all levels | unseen car models L0 | web photos, 8-bin | "
        "KITTI held-out L0 | KITTI held-out, all | median error (deg) | wrong way round | "
        "KITTI all cars L0 (no real label) |"
    )
    lines = [head, "|---|---|---|---|---|---|---|---|---|---|"]
    for m, r in res.items():
        b = r["rendered"]["by_occlusion"]
        lv0 = next(iter(b))
        un = r.get("unseen")
        un_cell = _pct(next(iter(un["by_occlusion"].values()))["acc_pi_6"]) if un else "-"
        ph = r.get("photos", {}).get("coarse_viewpoint")
        ph_cell = f"{_pct(ph['accuracy'])} (n={ph['n']})" if ph else "-"
        both = _kitti_cells(_joined(r.get("kitti_test"), r.get("kitti_train")))[0]
        cells = [LABELS[m].format(shots=shots), _pct(b[lv0]["acc_pi_6"]), _pct(r["rendered"]["overall"]["acc_pi_6"])]
        cells += [un_cell, ph_cell] + _kitti_cells(r.get("kitti_test")) + [both]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def _views_table(res: dict[str, dict[str, Any]], shots: int) -> list[str]:
    if not any("photos" in r for r in res.values()):
        return []
    lines = [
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
    return lines


def write_report_real(
    out: Path,
    res: dict[str, dict[str, Any]],
    prof: Any,
    data: Path,
    sources: dict[str, Any],
    times: dict[str, float],
    command: str,
    pending: list[str] | None = None,
) -> Path:
    """``report.md`` from the evaluations (nothing typed in): the models side by side.

    Args:
        res: per model folder name, its evaluations: ``rendered`` (the rendered test split),
            optionally ``unseen`` (renders of car models never rendered for training), ``photos``
            (the web photos), ``kitti_test`` (the held-out KITTI cars), ``kitti_train`` (the
            protocol's training cars, for the models that use no real label).
        prof: the :class:`nvsm.demo_real.RealDemoProfile`.
        sources: ``photos``, ``eval_photos``, ``kitti``, ``unseen`` (the converted datasets) and
            ``pool``, ``kitti_source`` (where they were converted from, as the user gave them or
            under ``<shared>``, so that the page names no path of this machine), ``pool_convert``,
            ``photo_convert``, ``unseen_desc``.
        pending: the models still to come (an interrupted or running demo).
    """
    shots = prof.nvsm_shots
    lines = [f"# nvsm demo --real ({prof.name} profile)", ""]
    lines += provenance_lines(command, data, [machine()])
    lines += [
        "Pose models of cars trained from **rendered labels**, the real-pool NVSM also from unlabelled "
        "real photos, and `nvsm-kitti7` from **7 real KITTI labels** as well (the only model that sees a "
        "real label), measured on real photographs. The web photos' labels and the held-out KITTI cars "
        "only score the finished models.",
        "",
    ]
    lines += _source_lines(sources) + [""]
    lines += _main_table(res, shots)
    lines += [
        "",
        "Acc@pi/6 in %; KITTI held-out: the `test` cars of the KITTI conversion, never trained on by any "
        "model (Acc@pi/6 at KITTI occlusion 0 ± its binomial standard error, over all levels, the median "
        "rotation error, the share read the wrong way round: error above 150 degrees); KITTI all cars: "
        "the held-out and the protocol's training cars together, for the models that use no real label.",
    ]
    if "nvsm" not in res and not pending:
        lines += ["", "The real-pool model was not trained: no real photos were found (pass `--real-pool DIR`)."]
    if "nvsm-kitti7" not in res and not pending:
        lines += ["", "The KITTI-label model was not trained: no KITTI cars were found."]
    if pending:
        lines += ["", f"Still to come (the demo writes this page after each model): {', '.join(pending)}."]
    lines += _views_table(res, shots)
    if "nvsm" in res:
        em = em_rounds_lines(out / "nvsm")
        lines += ["", "## The real-pool model's EM rounds", "", "![EM](nvsm/em.png)", ""] + em
    total = sum(times.values())
    lines += ["", f"Time: {total / 60:.1f} minutes over all stages (the sum of the stage seconds below)."]
    lines += settings_lines("Settings and time", times, asdict(prof))
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path
