"""The paper's KITTI few-shot protocol on real cars (section 4): NeMo and NVSM from 7, 20 or 50
labelled cars, the rest of the training cars unlabelled, scored on held-out test cars.

``nvsm kitti-protocol`` (:func:`run_protocol`) does all of it into one folder::

    <out>/data/shots<N>/        the protocol dataset of each budget (nvsm.data.protocol.protocol_dataset)
    <out>/<method>-shots<N>/    one run folder per method and budget, with eval_test.json
    <out>/summary.json          the scores of every run (kitti_scores)
    <out>/report.md             the same as a table, with the command, data, machine and settings

Training follows a profile (:data:`PROFILES`, the experiments ``kitti-protocol/<name>`` of
:mod:`nvsm.experiments`; ``default`` is ``nvsm demo --real``'s: the ImageNet
trunk frozen, NeMo 300 steps, NVSM 300 warm-up steps on the labels then 3 EM rounds of 100 steps
with the pool of unlabelled cars; ``short``: half of it, NeMo 150 steps, NVSM 150 warm-up steps
and 2 rounds of 60). NeMo trains on every record of the dataset's ``train`` split
(the few real labels and any ``--extra-labelled`` rendered labels), NVSM on the same labels plus
the ``pool`` split. Each finished run is reused (an interrupted protocol resumes).

:func:`train_kitti7` is the one model ``nvsm demo --real`` adds: NVSM from 7 real KITTI labels +
rendered labels + the real pool.

Scores (:func:`kitti_scores`) on the test split: Acc@pi/6 at KITTI occlusion 0 and over all levels,
the median rotation error, and the share of cars read the wrong way round (rotation error above
150 degrees), each with its binomial standard error ``sqrt(p (1 - p) / n)``.
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

from nvsm.configs.kitti_protocol import ProtocolSettings
from nvsm.data.format import Dataset
from nvsm.data.protocol import protocol_dataset
from nvsm.evaluation import evaluate, metrics_markdown
from nvsm.experiments import write_experiment_config
from nvsm.experiments.kitti import METHODS, PROFILES, SHOTS, ProtocolProfile, fewshot_run  # noqa: F401 (SHOTS)
from nvsm.io import load_checkpoint, machine, write_json, write_text
from nvsm.model import PoseModel
from nvsm.report import provenance_lines

log = logging.getLogger(__name__)

WRONG_WAY_DEG = 150.0
"""A car whose rotation error exceeds this is counted as read the wrong way round."""


def binomial_se(p: float, n: int) -> float:
    """Standard error of a share ``p`` measured on ``n`` items, ``sqrt(p (1 - p) / n)`` (0 when ``n == 0``)."""
    return math.sqrt(p * (1.0 - p) / n) if n else 0.0


def kitti_scores(res: dict[str, Any]) -> dict[str, Any]:
    """The protocol's scores from an :func:`nvsm.train.evaluate` result (its ``predictions``).

    Returns:
        ``{"n", "n_l0", "acc_pi_6_l0", "acc_pi_6_all", "median_deg", "wrong_way", "se_l0", "se_all",
        "se_wrong_way"}``: shares in [0, 1], the median in degrees; failed or unreadable cars count
        with their reported error (90 degrees).
    """
    errs = [p["error_deg"] for p in res["predictions"] if p["error_deg"] is not None]
    l0 = [p["error_deg"] for p in res["predictions"] if p["error_deg"] is not None and p["occlusion_level"] == 0]
    n, n0 = len(errs), len(l0)
    acc = sum(e <= 30.0 for e in errs) / n if n else float("nan")
    acc0 = sum(e <= 30.0 for e in l0) / n0 if n0 else float("nan")
    wrong = sum(e > WRONG_WAY_DEG for e in errs) / n if n else float("nan")
    s = sorted(errs)
    med = (s[(n - 1) // 2] + s[n // 2]) / 2 if n else float("nan")
    return {
        "n": n,
        "n_l0": n0,
        "acc_pi_6_l0": acc0,
        "acc_pi_6_all": acc,
        "median_deg": med,
        "wrong_way": wrong,
        "se_l0": binomial_se(acc0, n0),
        "se_all": binomial_se(acc, n),
        "se_wrong_way": binomial_se(wrong, n),
    }


def _finished(run: Path) -> bool:
    return (run / "model.pt").exists() and not load_checkpoint(run / "model.pt", "model").get("stopped_early", False)


def train_fewshot(
    method: str, data: str | Path, run: str | Path, prof: ProtocolProfile, seed: int = 0, progress: bool = True
) -> Path:
    """Train ``method`` (``nemo`` or ``nvsm``) on a protocol dataset into the run folder ``run``,
    through the method registry (the run of :func:`nvsm.experiments.kitti.fewshot_run`).

    Raises:
        ValueError: an unknown method.
    """
    fewshot_run(method, data, prof, seed).fit(Path(run), progress=progress)
    return Path(run)


def evaluate_test(run: Path, data: Path, progress: bool = True) -> dict[str, Any]:
    """Evaluate ``run`` on ``data``'s test split, cached in ``run/eval_test.json`` (and ``.md``)."""
    path = run / "eval_test.json"
    if path.exists():
        return json.loads(path.read_text())
    model, ck = PoseModel.load(run / "model.pt")
    res = evaluate(model, Dataset(data).split(model.config.category, "test"), progress=progress)
    res.update({"run": str(run), "data": str(data), "split": "test", "method": ck["method"]})
    res["kitti_scores"] = kitti_scores(res)
    write_json(path, res, "evaluation")
    write_text(run / "eval_test.md", metrics_markdown(res, f"{ck['method']} on {data} test"), "evaluation")
    return res


def ensure_protocol_data(
    real: str | Path,
    out: Path,
    shots: int,
    seed: int,
    extra_labelled: list | tuple,
    extra_unlabelled: list | tuple,
    progress: bool,
) -> Path:
    """The protocol dataset at ``out``, written unless it is there with the same settings.

    Raises:
        ValueError: ``out`` holds a protocol dataset made with other settings.
    """
    want = {
        "data": str(real),
        "shots": int(shots),
        "seed": int(seed),
        "extra_labelled": [str(p) for p in extra_labelled],
    }
    if (out / "dataset.json").exists():
        gen = Dataset(out).meta.get("generator", {})
        have = {k: gen.get(k) for k in want}
        if have != want:
            raise ValueError(f"{out}: a protocol dataset made with {have}, not {want}; choose another --out")
        return out
    return protocol_dataset(
        real,
        out,
        "car",
        shots,
        seed,
        extra_labelled=list(extra_labelled),
        extra_unlabelled=list(extra_unlabelled),
        progress=progress,
    )


def train_kitti7(
    real: str | Path,
    rendered: str | Path,
    out: str | Path,
    pool: list[str] | tuple = (),
    data_dir: str | Path | None = None,
    seed: int = 0,
    profile: ProtocolProfile | None = None,
    progress: bool = True,
) -> Path:
    """NVSM from 7 real KITTI labels + rendered labels + the real pool, trained into the run folder ``out``.

    Args:
        real: converted KITTI cars (``nvsm data kitti``) whose ``car/train`` gives the 7 labels
            (spread over pose space, :func:`nvsm.data.splits.fewshot_split` with ``seed``) and the
            unlabelled pool, and whose ``car/test`` is held out.
        rendered: the rendered labels (``nvsm data synth``), at the KITTI cars' crop scale.
        pool: more unlabelled sources for the pool, ``DATA`` or ``DATA:SPLIT`` (e.g. real photos).
        data_dir: where the protocol dataset is written (default ``<out>-data``).

    Returns:
        The run folder (its model is scored on the held-out cars in ``eval_test.json``).
    """
    prof = profile or PROFILES["default"]
    out = Path(out)
    data = Path(data_dir) if data_dir is not None else out.parent / f"{out.name}-data"
    ensure_protocol_data(real, data, 7, seed, [rendered], list(pool), progress)
    if not _finished(out):
        train_fewshot("nvsm", data, out, prof, seed, progress)
    evaluate_test(out, data, progress)
    return out


def run_protocol(
    real: str | Path,
    out: str | Path = ProtocolSettings.out,
    shots: tuple[int, ...] = ProtocolSettings.shots,
    methods: tuple[str, ...] = ProtocolSettings.methods,
    extra_labelled: list | tuple = ProtocolSettings.extra_labelled,
    extra_unlabelled: list | tuple = ProtocolSettings.extra_unlabelled,
    seed: int = ProtocolSettings.seed,
    profile: str | ProtocolProfile = ProtocolSettings.profile,
    progress: bool = True,
    command: str = "nvsm kitti-protocol",
) -> Path:
    """The whole protocol (see the module docstring); returns the path of ``report.md``. The defaults
    are :class:`~nvsm.configs.kitti_protocol.ProtocolSettings`' (``nvsm kitti-protocol``'s).

    Raises:
        ValueError: an unknown method or profile; a bad source (:func:`nvsm.data.protocol.protocol_dataset`).
    """
    prof = PROFILES[profile] if isinstance(profile, str) else profile
    bad = [m for m in methods if m not in METHODS]
    if bad:
        raise ValueError(f"--methods: unknown {bad}; choose from {METHODS}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    context = dict(real=str(real), shots=list(shots), methods=list(methods), seed=seed)
    context.update(extra_labelled=[str(p) for p in extra_labelled], extra_unlabelled=[str(p) for p in extra_unlabelled])
    write_experiment_config(out, prof, **context)
    rows = []
    for n in shots:
        data = ensure_protocol_data(
            real, out / "data" / f"shots{n}", n, seed, extra_labelled, extra_unlabelled, progress
        )
        for m in methods:
            run = out / f"{m}-shots{n}"
            t = time.perf_counter()
            if not _finished(run):
                log.info("training %s from %d real labels on %s", m, n, data)
                train_fewshot(m, data, run, prof, seed, progress)
            res = evaluate_test(run, data, progress)
            rows.append(
                {"method": m, "shots": n, "run": str(run), "seconds": time.perf_counter() - t, **kitti_scores(res)}
            )
            write_json(out / "summary.json", {"profile": asdict(prof), "rows": rows}, "summary")
            report = write_report(out, rows, prof, real, extra_labelled, extra_unlabelled, command)
    return report


def _pct(p: float, se: float) -> str:
    return "-" if math.isnan(p) else f"{100 * p:.1f} ± {100 * se:.1f}"


def write_report(
    out: Path,
    rows: list[dict[str, Any]],
    prof: ProtocolProfile,
    real: str | Path,
    extra_labelled: list | tuple,
    extra_unlabelled: list | tuple,
    command: str,
) -> Path:
    """``report.md``: one row per method and budget, from the evaluations (nothing typed in)."""
    lines = ["# KITTI few-shot protocol", ""]
    lines += provenance_lines(command, Path(real), [machine()])
    extra = ", ".join(f"`{p}`" for p in extra_labelled) or "none"
    lines += [
        f"Labelled: 7/20/50 cars of `{real}` car/train (and every rendered label of {extra}); "
        f"unlabelled pool: the rest of car/train"
        + (f" and {', '.join(map(str, extra_unlabelled))}" if extra_unlabelled else "")
        + "; scored on car/test (held out).",
        "",
        "± is the binomial standard error sqrt(p(1-p)/n).",
        "",
        "| method | real labels | Acc@pi/6 L0 (%) | Acc@pi/6 all (%) | median error (deg) | wrong way round (%) |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['method']} | {r['shots']} | {_pct(r['acc_pi_6_l0'], r['se_l0'])} (n={r['n_l0']}) | "
            f"{_pct(r['acc_pi_6_all'], r['se_all'])} (n={r['n']}) | {r['median_deg']:.1f} | "
            f"{_pct(r['wrong_way'], r['se_wrong_way'])} |"
        )
    lines += ["", "Settings: " + json.dumps(asdict(prof), sort_keys=True), ""]
    path = out / "report.md"
    write_text(path, "\n".join(lines), "report")
    return path
