"""``tables.md`` and the plots from ``results.json`` (:func:`write_tables`), and NVSM's lead over each
baseline (:func:`nvsm_lead`)."""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any

from nvsm.bench.config import PROFILE_DIR, BenchConfig
from nvsm.bench.plan import plan_jobs
from nvsm.methods import get_method, list_methods
from nvsm.report import provenance_lines
from nvsm.viz import save_figure

log = logging.getLogger(__name__)


def flat_records(res: dict[str, Any]) -> list[dict[str, Any]]:
    """All result records of the finished runs."""
    return [r for run in res["runs"].values() if run["status"] == "ok" for r in run["records"]]


def _mean(xs):
    xs = [x for x in xs if x is not None and not (isinstance(x, float) and math.isnan(x))]
    return sum(xs) / len(xs) if xs else float("nan")


def _pick(recs, m, s=None, c=None, lv=0):
    """The records of method ``m`` (and budget ``s``, category ``c`` when given) at level ``lv``."""
    return [
        r
        for r in recs
        if r["method"] == m
        and (s is None or r["shots"] == s)
        and (c is None or r["category"] == c)
        and r["occlusion_level"] == lv
    ]


def _category_mean(rs, key):
    """Mean over seeds per category, then over categories (``nan`` without records)."""
    return _mean([_mean([r[key] for r in rs if r["category"] == c]) for c in {r["category"] for r in rs}])


def bench_command(cfg: BenchConfig) -> str:
    """The ``nvsm bench`` command line that runs the profile ``cfg`` into its output folder."""
    spec = cfg.name if (PROFILE_DIR / f"{cfg.name}.yaml").exists() else f"PROFILE.yaml (profile {cfg.name})"
    return f"nvsm bench --config {spec}" + (f" --out {cfg.out}" if cfg.out else "")


def write_tables(res: dict[str, Any], out: Path, cfg: BenchConfig) -> Path:
    """``tables.md`` and the plots from ``results.json`` (nothing typed in; no plots while no run has
    finished)."""
    recs = flat_records(res)
    methods = [m for m in list_methods() if any(r["method"] == m for r in recs)]
    shots = sorted({r["shots"] for r in recs})
    cats = sorted({r["category"] for r in recs})
    levels = sorted({r["occlusion_level"] for r in recs})
    seeds = sorted({r["seed"] for r in recs})
    machines = [run["machine"] for run in res["runs"].values() if run.get("status") == "ok" and "machine" in run]
    lines = [
        f"# nvsm bench: {cfg.name}",
        "",
        *provenance_lines(bench_command(cfg), cfg.data, machines),
        f"Categories {', '.join(cats)}, seeds {seeds}; every number is the mean over categories and seeds of "
        "the test accuracy at L0 (no occlusion) unless a column says otherwise. The tables are computed from "
        "`results.json` (`--tables-only` rewrites them without running anything).",
        "",
    ]
    planned = plan_jobs(cfg)
    done = {k for k, run in res["runs"].items() if run["status"] == "ok"}
    missing = [j.key for j in planned if j.key not in done]
    if missing:
        lines += [
            f"**Partial: {len(planned) - len(missing)} of {len(planned)} runs of the profile have finished** "
            f"(next to run: {', '.join(missing[:3])}{', ...' if len(missing) > 3 else ''}). "
            "A value marked * is the mean over the finished runs only, not over the profile's "
            f"{len(cfg.categories)} categories x {len(cfg.seeds)} seeds.",
            "",
        ]
    want = {(c, sd) for c in cfg.categories for sd in cfg.seeds}

    def star(rs) -> str:
        return "*" if missing and not want <= {(r["category"], r["seed"]) for r in rs} else ""

    lines += _table1(recs, methods, shots, star)
    lines += _per_category(recs, methods, shots, cats, star)
    lines += _against_nvsm(recs, methods, shots)
    lines += _table2(recs, methods, shots, levels, star)
    lines += _pseudo_lines(res, planned)
    lines += _tail_lines(res)
    (out / "tables.md").write_text("\n".join(lines))
    if recs:  # nothing to plot before a run has finished
        _plots(recs, methods, shots, levels, out)
    return out / "tables.md"


def _table1(recs, methods, shots, star) -> list[str]:
    """Markdown: table 1, the mean over categories at L0 per budget (``star`` marks partial means)."""
    lines = [
        "## Table 1: mean over categories, L0",
        "",
        "| method | " + " | ".join(f"{s} labels: Acc@pi/6 | Acc@pi/18 | median (deg)" for s in shots) + " |",
        "|---|" + "---|---|---|" * len(shots),
    ]
    for m in methods:
        cells = []
        for s in shots:
            rs = _pick(recs, m, s)
            cells += (
                [
                    f"{100 * _category_mean(rs, 'acc_pi_6'):.1f}{star(rs)}",
                    f"{100 * _category_mean(rs, 'acc_pi_18'):.1f}{star(rs)}",
                    f"{_category_mean(rs, 'median_error_deg'):.1f}{star(rs)}",
                ]
                if rs
                else ["-"] * 3
            )
        lines.append(f"| {get_method(m).title} | " + " | ".join(cells) + " |")
    return lines


def _per_category(recs, methods, shots, cats, star) -> list[str]:
    """Markdown: Acc@pi/6 at L0 per category, method and budget."""
    lines = [
        "",
        "## Per category: Acc@pi/6 (%) at L0",
        "",
        "| method | labels | " + " | ".join(cats) + " | mean |",
        "|---|---|" + "---|" * (len(cats) + 1),
    ]
    for m in methods:
        for s in shots:
            vals = [_mean([r["acc_pi_6"] for r in _pick(recs, m, s, c)]) for c in cats]
            rs = _pick(recs, m, s)
            lines.append(
                f"| {get_method(m).title} | {s} | "
                + " | ".join(f"{100 * v:.1f}" if not math.isnan(v) else "-" for v in vals)
                + (f" | {100 * _mean(vals):.1f}{star(rs)} |" if rs else " | - |")
            )
    return lines


def _table2(recs, methods, shots, levels, star) -> list[str]:
    """Markdown: table 2, Acc@pi/6 per occlusion level (and the share of L0 kept at the top level)."""
    top = levels[-1] if levels else 0  # no level without a finished run (every run failed)
    lines = [
        "",
        "## Table 2: Acc@pi/6 (%) per occlusion level, mean over categories",
        "",
        "| method | labels | "
        + " | ".join(f"L{lv}" for lv in levels)
        + (f" | kept at L{top} (% of L0) |" if top else " |"),
        "|---|---|" + "---|" * (len(levels) + bool(top)),
    ]
    for m in methods:
        for s in shots:
            per_level = [_pick(recs, m, s, None, lv) for lv in levels]
            accs = [100 * _category_mean(rs, "acc_pi_6") for rs in per_level]
            cells = [f"{a:.1f}{star(rs)}" if rs else "-" for a, rs in zip(accs, per_level)]
            if top:
                cells.append(
                    f"{100 * accs[-1] / accs[0]:.0f}{star(_pick(recs, m, s))}"
                    if accs[0] > 0 and not math.isnan(accs[-1])
                    else "-"
                )
            lines.append(f"| {get_method(m).title} | {s} | " + " | ".join(cells) + " |")
    return lines


def _pseudo_lines(res: dict[str, Any], planned: list) -> list[str]:
    """Markdown: every finished run's pseudo-labels (in plan order, re-runs included)."""
    order = {j.key: i for i, j in enumerate(planned)}
    pl = sorted(
        (
            (k, run)
            for k, run in res["runs"].items()
            if run["status"] == "ok" and run["records"] and run["records"][0].get("pseudo")
        ),
        key=lambda kv: order.get(kv[0], len(order)),
    )  # in the order the runs are planned, re-runs included
    if not pl:
        return []
    lines = [
        "",
        "## Pseudo-labels (training pool; accuracy against the ground truth the training never sees)",
        "",
        "| run | pseudo-labelled | within pi/6 (%) | median error (deg) |",
        "|---|---|---|---|",
    ]
    for k, run in pl:
        seen = set()
        for r in run["records"]:
            p = r["pseudo"]
            if r["category"] in seen or not p:
                continue
            seen.add(r["category"])
            acc = f"{100 * p['pseudo_acc_pi_6']:.1f}" if p.get("pseudo_acc_pi_6") is not None else "-"
            med = f"{p['pseudo_median_error_deg']:.1f}" if p.get("pseudo_median_error_deg") is not None else "-"
            lines.append(
                f"| {k}{'' if k.split('/')[1] != 'all' else ' ' + r['category']} | {p.get('n_pseudo')} / "
                f"{p.get('pool')} | {acc} | {med} |"
            )
    return lines


def _tail_lines(res: dict[str, Any]) -> list[str]:
    """Markdown: the failed runs, the summed run time and the machine."""
    lines = []
    failed = [k for k, run in res["runs"].items() if run["status"] != "ok"]
    if failed:
        lines += ["", f"Failed runs ({len(failed)}): " + ", ".join(failed) + " (see their error.txt)."]
    secs = sum(run.get("seconds") or 0.0 for run in res["runs"].values())
    mach = next((run["machine"] for run in res["runs"].values() if "machine" in run), {})
    shared = any(ran_beside_others(run) for run in res["runs"].values())
    side = " (some ran side by side, `parallel`, each on a share of the threads: their times overlap)" if shared else ""
    return lines + [
        "",
        f"Run time summed over the runs: {secs / 60:.1f} minutes{side}, on {mach.get('cpus')} CPUs "
        f"({mach.get('processor')}, GPU: {mach.get('cuda')}); "
        f"results in `results.json`, plots `accuracy_vs_labels.png`, `accuracy_vs_occlusion.png`.",
        "",
    ]


def ran_beside_others(run: dict[str, Any]) -> bool:
    """Whether a run's time overlaps other runs' on the same CPUs: it ran in this machine's worker
    pool (``pool``/``local`` executor) with more than one slot and no GPU of its own. Cluster jobs and
    runs pinned to a GPU do not count; runs recorded before placements were (no ``placement``) count
    when their torch threads were fewer than the machine's CPUs."""
    place = run.get("placement")
    if place is None:
        mach = run.get("machine", {})
        return mach.get("torch_threads", 0) < (mach.get("cpus") or 0)
    return place.get("executor") in ("pool", "local") and place.get("slots", 1) > 1 and place.get("device") is None


def nvsm_lead(recs: list[dict[str, Any]], other: str, shots: int, level: int = 0) -> tuple[float, float, int] | None:
    """NVSM's Acc@pi/6 minus ``other``'s, over the (category, seed) pairs both have finished.

    Returns ``(difference, standard_error, pairs)`` as fractions, or ``None`` when they share no pair.
    The difference is the mean over the shared pairs of the two accuracies' difference, so a partial
    block compares like with like. The standard error is the test set's binomial sampling error alone,
    unpaired, ``sqrt(sum_i p_i (1 - p_i) / n_i + q_i (1 - q_i) / m_i) / pairs``; both methods are scored on
    the same images, so it overstates the noise of the difference, and seed-to-seed training variation
    is not in it.
    """

    def by_pair(m):
        return {(r["category"], r["seed"]): r for r in _pick(recs, m, shots, None, level)}

    a, b = by_pair("nvsm"), by_pair(other)
    pairs = sorted(set(a) & set(b))
    if not pairs:
        return None
    diff = sum(a[k]["acc_pi_6"] - b[k]["acc_pi_6"] for k in pairs) / len(pairs)
    var = sum(r["acc_pi_6"] * (1 - r["acc_pi_6"]) / r["n"] for k in pairs for r in (a[k], b[k]))
    return diff, math.sqrt(var) / len(pairs), len(pairs)


def _against_nvsm(recs, methods, shots) -> list[str]:
    """Markdown: NVSM minus each baseline per budget, with its standard error (see :func:`nvsm_lead`)."""
    others = [m for m in methods if m != "nvsm"]
    if "nvsm" not in methods or not others:
        return []
    lines = [
        "",
        "## NVSM minus each baseline: Acc@pi/6 (points) at L0",
        "",
        "Over the (category, seed) pairs both have finished (how many in brackets). +- is one standard error from "
        "the size of the "
        "test set alone (binomial, unpaired: an overestimate for two methods scored on the same images; "
        "seed-to-seed variation "
        "is not in it). A lead under two standard errors is within the noise.",
        "",
        "| baseline | " + " | ".join(f"{s} labels" for s in shots) + " |",
        "|---|" + "---|" * len(shots),
    ]
    for m in others:
        cells = []
        for s in shots:
            got = nvsm_lead(recs, m, s)
            cells.append("-" if got is None else f"{100 * got[0]:+.1f} +- {100 * got[1]:.1f} ({got[2]})")
        lines.append(f"| {get_method(m).title} | " + " | ".join(cells) + " |")
    return lines


def _plots(recs, methods, shots, levels, out: Path) -> None:
    import matplotlib  # imported on use: about a second of start-up that only plots need

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def mean(m, s, lv):
        return 100 * _category_mean(_pick(recs, m, s, None, lv), "acc_pi_6")

    fig, ax = plt.subplots(figsize=(5, 3.5))
    for m in methods:
        ax.plot(shots, [mean(m, s, 0) for s in shots], "o-", color=get_method(m).colour, label=get_method(m).title)
    ax.set_xlabel("labelled images")
    ax.set_ylabel("Acc@pi/6 at L0 (%)")
    ax.set_xticks(shots)
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    save_figure(fig, out / "accuracy_vs_labels.png")
    fig, axes = plt.subplots(1, len(shots), figsize=(4 * len(shots), 3.4), sharey=True, squeeze=False)
    for ax, s in zip(axes[0], shots):
        for m in methods:
            ax.plot(
                levels, [mean(m, s, lv) for lv in levels], "o-", color=get_method(m).colour, label=get_method(m).title
            )
        ax.set_title(f"{s} labels", fontsize=9)
        ax.set_xlabel("occlusion level")
        ax.set_xticks(levels, [f"L{lv}" for lv in levels])
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("Acc@pi/6 (%)")
    axes[0][0].legend(fontsize=8)
    save_figure(fig, out / "accuracy_vs_occlusion.png")
