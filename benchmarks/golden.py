"""Golden outputs: record what today's code computes, and check that a refactor computes the same.

    python benchmarks/golden.py record OUTDIR [--only STAGE,...]
    python benchmarks/golden.py compare OUTDIR [--only STAGE,...] [--atol 0] [--keep DIR] [--ignore GLOB ...]
    python benchmarks/golden.py compare OUTDIR --against DIR        # two recordings, no re-run

Every stage runs small seeded trainings and evaluations through interfaces meant to survive a
refactor -- the ``nvsm`` commands (``python -m nvsm ...`` in a subprocess) and the public Python API
(``nvsm.load_run``, ``LoadedRun.predict``, ``nvsm.evaluate``) -- in a temporary working folder, with
one CPU thread (``OMP_NUM_THREADS=1``, ``MKL_NUM_THREADS=1``, ``torch.set_num_threads(1)``) and
``PYTHONHASHSEED=0``, and keeps what they wrote:

=============  ==================================================================================
stage          what is recorded
=============  ==================================================================================
nemo           ``nvsm data synth --procedural`` (a 12 + 3 x 4 image car set: every file's sha256),
               ``nvsm train --method nemo`` (4 epochs of 2 steps: ``log.jsonl``, ``config.json``,
               every tensor of ``model.pt``), ``nvsm eval`` (default schedule; and
               ``--steps 10 --starts 2 --flip-test --front-back``): the eval JSON with its
               per-image predictions; the API: ``load_run(...).predict`` on 2 test images and
               ``nvsm.evaluate(..., limit=4, steps=5)``
nemo-resume    the same NeMo run trained 1 epoch, then resumed to 4 (``--epochs``): its log and
               weights, and whether both equal the uninterrupted run's
nvsm           ``nvsm train --method nvsm``: 3 labels, warm-up 2 steps, 2 EM rounds of 2 steps, no
               refinement (the paper's pseudo-labels): ``em_log.jsonl``, ``rounds/round_XX.json``
               (every pseudo-label: id, pose, score), weights, ``nvsm eval``
nvsm-refine    the same with ``--refine-steps 5`` (render-and-compare refinement of pseudo-labels)
nvsm-select    the same with ``--balance-views 3 --mirror-tolerance-deg 60`` (nvsm.pool_select)
nvsm-resume    the NVSM run trained 1 round, then resumed to 2 (``--rounds``), and whether it equals
               the uninterrupted run (it need not today: NVSM re-seeds per round)
anchors        ``nvsm train --method anchors`` (ImageNet-free tiny anchors model) and ``nvsm eval``
classifiers    ``nvsm bench`` with the classification baselines only (spec, gene; car + boat): every
               run's ``classifier.pt`` tensors, logs, ``results.json``
bench          ``nvsm bench`` with spec, gene, nemo and nvsm on car + boat (the tiny profile of
               tests/test_bench.py): ``results.json``, ``tables.md``, every run's files
demo           ``nvsm demo --quick`` (slow): the data's digests, every model's logs, rounds, eval
               JSON and weight hashes, ``matching.json``
demo-real      ``nvsm demo --real --quick`` (slow; needs the shared data, ``--shared``, passed to
               the code as ``$NVSM_SHARED``): the same for its five models and its datasets
=============  ==================================================================================

Removed before anything is stored: times, durations, memory peaks, dates, host names, process ids
(:data:`VOLATILE`), and absolute paths (the working folder, the repository, the shared folder and
the home folder become ``<WORK>``, ``<REPO>``, ``<SHARED>``, ``<HOME>``). Floats are stored as
JSON numbers (Python writes the shortest repr, so they round-trip bit for bit); tensors as dtype,
shape, sha256 of their bytes and float64 sums, plus (the tiny stages only) their values in
``OUTDIR/tensors/`` so that a difference can be measured.

``OUTDIR`` holds one ``<stage>.json`` per stage and ``manifest.json`` (commit, versions, the
seconds each stage took; not compared). ``record --only`` adds or replaces the stages named and
keeps the others. ``--only`` takes stage names and the groups ``fast`` (all but the demos) and
``slow`` (the demos).

``compare`` re-runs the stages (default: every stage ``OUTDIR`` holds) with the code on
``PYTHONPATH`` into a temporary folder (``--keep DIR`` keeps it: a recording of its own) and
compares value by value: equal by default (floats bit for bit; NaN equals NaN), or within
``--atol``. It prints one row per stage -- values compared, identical or not, the largest absolute
difference, the first values that differ -- and exits 1 on any difference, a value missing from the
new run, or a stage that failed. Values that only the new run has (a new file, a new key) are
counted and listed, not failures. ``--ignore GLOB`` leaves out the values whose path matches
(``stage:item/key...``, e.g. ``'nvsm:run/em_log.jsonl/*/tau'``), for outputs a documented change
is meant to change; ``-v`` lists every difference. ``--against DIR`` compares with a recording made
before (e.g. a ``--keep`` folder) instead of re-running.

Typical use in a refactoring branch::

    export PYTHONPATH=$PWD/src
    python benchmarks/golden.py compare /work/golden/base --only fast     # about 5 minutes
    python benchmarks/golden.py compare /work/golden/base --only demo     # the slow stages

Every command line the stages run is built in :class:`Commands`; a refactor that renames a flag or
moves a file adapts that one class (and :data:`RUN_FILES`).
"""

from __future__ import annotations

import argparse
import fnmatch
import hashlib
import importlib.util
import json
import logging
import math
import os
import platform
import re
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

log = logging.getLogger("golden")

REPO = Path(__file__).resolve().parents[1]
DEFAULT_SHARED = Path(
    os.environ.get("NVSM_SHARED")
    or next((str(p) for p in (REPO.parent / "shared", REPO.parent.parent / "shared") if p.is_dir()), "../shared")
)
"""The shared data of demo-real: ``$NVSM_SHARED``, else ``../shared`` beside the repository or beside
its folder (a worktree under ``/work/wt``)."""
FORMAT = 1
"""Version of the files this script writes (``manifest.json``)."""

VOLATILE = re.compile(
    r"(^|_)(seconds|secs|minutes|hours|time|times|timestamp|date|created|started|finished|elapsed|duration"
    r"|rss|host|hostname|pid|pids|machine|when)(_|$)"
)
"""Keys whose values vary between two runs of the same code (times, memory, dates, hosts, pids);
dropped wherever they occur. ``max_minutes`` (a setting, the same in both) goes with them."""

VOLATILE_LINE = re.compile(r"(?i)(^- machine:|run time|\b\d+(\.\d+)?\s*(s|sec|secs|seconds|min|minutes|h|hours)\b)")
"""Lines of a markdown table page that carry the machine or a duration (dropped from ``tables.md``)."""

RUN_FILES = {
    "json": ("*.json",),
    "jsonl": ("*.jsonl",),
    "yaml": ("*.yaml",),
    "checkpoint": ("model.pt", "classifier.pt"),
    "skip": ("times.json", "elapsed.json", "checkpoint.pt", "*.lock"),
}
"""Which files of a run folder are recorded (patterns on the path relative to the folder; ``skip``
wins): JSON, JSON lines and model checkpoints (their tensors and plain data). Pictures, markdown
reports (they carry the machine and the times) and resume checkpoints (optimiser state) are not."""


# ----------------------------------------------------------------------------------- commands


class Commands:
    """Every ``nvsm`` command line of the stages (argument lists after ``python -m nvsm``), in one
    place: the stable flags of the CLI. Paths are relative to the working folder."""

    TINY_MODEL = "--no-pretrained --dim 16 --n-vertices 300 --clutter-size 64 --bg-per-image 4".split()
    """A randomly initialised backbone with small banks (tests/test_train.py's tiny settings)."""

    DATASETS = {
        # tests/test_train.py's tiny set: 12 training images, 3 test images at each occlusion level
        "tiny-car": "--categories car --train 12 --test 3 --scale 0.25 --seed 1".split(),
        # tests/test_bench.py's: two categories, 10 + 3 x 4 images each
        "tiny-car-boat": "--categories car boat --train 10 --test 3 --scale 0.25 --seed 3".split(),
    }

    @staticmethod
    def synth(name: str) -> list[str]:
        return ["data", "synth", "--procedural", *Commands.DATASETS[name], "--out", f"data/{name}", "--no-progress"]

    @staticmethod
    def train(method: str, out: str, data: str, *options: str) -> list[str]:
        cmd = ["train", "--method", method, "--data", f"data/{data}", "--category", "car", "--out", out]
        return [*cmd, *Commands.TINY_MODEL, *options, "--no-progress"]

    NEMO = "--epochs 4 --batch-size 6 --flip".split()
    """NeMo on the 12 training images: 2 steps per epoch, mirrored images."""
    NVSM = (
        "--shots 3 --batch-size 4 --rounds 2 --steps-per-round 2 --warmup-steps 2 --elevation-offsets-deg 0 "
        "--refine-steps 0"
    ).split()
    """NVSM from 3 labels and a pool of 9: a 2-step warm-up, 2 EM rounds of 2 steps."""
    NVSM_VARIANTS = {
        "nvsm": [],
        "nvsm-refine": "--refine-steps 5".split(),
        "nvsm-select": "--balance-views 3 --mirror-tolerance-deg 60".split(),
    }
    ANCHORS = "--shots 3".split()

    EVALS = {
        "default": [],
        "flip-frontback": "--steps 10 --starts 2 --flip-test --front-back".split(),
    }
    """``nvsm eval`` variants: the default schedule (144 initial poses + 30 steps), and the test-time
    options of :class:`nvsm.pose.PoseConfig` (flags generated from it after the refactor)."""

    @staticmethod
    def eval(run: str, data: str, out: str, variant: str) -> list[str]:
        return ["eval", "--run", run, "--data", f"data/{data}", "--out", out, *Commands.EVALS[variant], "--no-progress"]

    @staticmethod
    def bench_profile(name: str, methods: list[str]) -> dict[str, Any]:
        """tests/test_bench.py's tiny profile (a YAML file for ``nvsm bench --config``)."""
        return dict(
            name=name,
            data="data/tiny-car-boat",
            out=f"runs/{name}",
            methods=methods,
            categories=["car", "boat"],
            shots=[3],
            seeds=[0],
            parallel=1,
            train=dict(batch_size=4, pretrained=False, dim=16, n_vertices=300, clutter_size=64, bg_per_image=4),
            nemo={"epochs": 1},
            final_passes=8,
            nvsm={"rounds": 1, "steps_per_round": 1, "elevation_offsets_deg": [0.0]},
            classifier={"steps": 2, "batch_size": 4, "pretrained": False},
        )

    @staticmethod
    def bench(config: str, out: str) -> list[str]:
        return ["bench", "--config", config, "--out", out, "--no-progress"]

    DEMO = "demo --quick --out runs/demo --no-progress".split()
    DEMO_REAL = "demo --real --quick --out runs/demo-real --no-progress".split()
    """The demos with their default data folders (``data/synth-quick``; ``data/synth-real-quick`` and the
    real datasets beside it, in the working folder); the real demo reads the shared data from ``$NVSM_SHARED``."""


# ------------------------------------------------------------------------------- normalising


@dataclass
class Paths:
    """Absolute paths replaced by placeholders in everything recorded."""

    work: Path
    shared: Path | None

    def subs(self) -> list[tuple[str, str]]:
        pairs = [(str(self.work.resolve()), "<WORK>"), (str(self.work), "<WORK>"), (str(REPO), "<REPO>")]
        if self.shared is not None:
            pairs += [(str(self.shared.resolve()), "<SHARED>"), (str(self.shared), "<SHARED>")]
        pairs.append((str(Path.home()), "<HOME>"))
        return sorted(set(pairs), key=lambda p: -len(p[0]))  # longest first


def clean(obj: Any, subs: list[tuple[str, str]]) -> Any:
    """``obj`` without :data:`VOLATILE` keys, with absolute paths replaced (tuples become lists)."""
    if isinstance(obj, dict):
        return {str(k): clean(v, subs) for k, v in obj.items() if not VOLATILE.search(str(k))}
    if isinstance(obj, (list, tuple)):
        return [clean(v, subs) for v in obj]
    if isinstance(obj, str):
        for a, b in subs:
            obj = obj.replace(a, b)
        return obj
    if isinstance(obj, Path):
        return clean(str(obj), subs)
    return obj


def nvsm_source() -> Path:
    """The folder the code under test is imported from (``PYTHONPATH`` wins over the installed
    package): this process's API calls and every ``python -m nvsm`` subprocess use it."""
    spec = importlib.util.find_spec("nvsm")
    if spec is None or spec.origin is None:
        raise SystemExit("nvsm is not importable: export PYTHONPATH=$PWD/src (the tree under test)")
    return Path(spec.origin).resolve().parents[1]


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def tensor_summary(t, file: str | None, key: str) -> dict[str, Any]:
    """A tensor as dtype, shape, sha256 of its bytes and float64 sums (``file``: where its values are)."""
    import torch

    t = t.detach().cpu().contiguous()
    data = (t.view(torch.int16) if t.dtype == torch.bfloat16 else t).numpy().tobytes()
    s = {"__tensor__": [str(t.dtype).replace("torch.", ""), list(t.shape)], "sha256": hashlib.sha256(data).hexdigest()}
    if t.numel() and not t.is_complex():
        d = t.double()
        s.update(sum=float(d.sum()), abs_sum=float(d.abs().sum()))
    if file is not None:
        s.update(file=file, key=key)
    return s


def load_checkpoint(path: Path) -> Any:
    import torch

    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception:  # older formats with other objects: the recording's own files only
        return torch.load(path, map_location="cpu", weights_only=False)


# ---------------------------------------------------------------------------------- recording


@dataclass
class Workspace:
    """One recording: the working folder the commands run in, and where the stages' files go."""

    work: Path
    out: Path
    shared: Path | None
    save_tensors: bool = True
    _done: dict[str, Any] = field(default_factory=dict)
    _n: int = 0

    @property
    def subs(self) -> list[tuple[str, str]]:
        return Paths(self.work, self.shared).subs()

    def env(self) -> dict[str, str]:
        env = dict(os.environ)
        env.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONHASHSEED="0", TQDM_DISABLE="1")
        env["PYTHONPATH"] = os.pathsep.join(p for p in (str(nvsm_source()), env.get("PYTHONPATH", "")) if p)
        if self.shared is not None:
            env["NVSM_SHARED"] = str(self.shared)
        else:
            env.pop("NVSM_SHARED", None)
        return env

    def nvsm(self, args: list[str]) -> None:
        """Run ``python -m nvsm ARGS`` in the working folder; its output goes to ``logs/``.

        Raises:
            RuntimeError: the command failed (with the end of its output).
        """
        self._n += 1
        logs = self.work / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        name = logs / f"{self._n:03d}-{'-'.join(a for a in args[:2] if not a.startswith('-'))}.log"
        log.info("nvsm %s", " ".join(args))
        with name.open("w") as fh:
            fh.write("nvsm " + " ".join(args) + "\n")
            fh.flush()
            rc = subprocess.run(
                [sys.executable, "-m", "nvsm", *args],
                cwd=self.work,
                env=self.env(),
                stdout=fh,
                stderr=subprocess.STDOUT,
            ).returncode
        if rc != 0:
            tail = "\n".join(name.read_text().splitlines()[-30:])
            raise RuntimeError(f"`nvsm {' '.join(args)}` exited with {rc}:\n{tail}")

    def once(self, key: str, fn: Callable[[], Any]) -> Any:
        """``fn()`` the first time ``key`` is asked for in this recording (data and runs shared by stages)."""
        if key not in self._done:
            self._done[key] = fn()
        return self._done[key]

    def data(self, name: str) -> str:
        """The tiny dataset ``name`` of :data:`Commands.DATASETS`, built once."""
        self.once(f"data/{name}", lambda: self.nvsm(Commands.synth(name)))
        return name

    # -- collecting

    def read_json(self, path: Path) -> Any:
        return clean(json.loads(path.read_text()), self.subs)

    def read_jsonl(self, path: Path) -> list[Any]:
        return [clean(json.loads(x), self.subs) for x in path.read_text().splitlines() if x.strip()]

    def checkpoint(self, path: Path, stage: str, item: str, keep_values: bool) -> dict[str, Any]:
        """A checkpoint's plain data, with a :func:`tensor_summary` in place of each tensor (values
        saved under ``tensors/`` when ``keep_values``)."""
        import torch

        ck = load_checkpoint(path)
        tensors: dict[str, Any] = {}
        rel = f"tensors/{stage}/{re.sub(r'[^A-Za-z0-9._-]+', '_', item)}.pt"
        file = rel if keep_values and self.save_tensors else None

        def walk(o: Any, key: str) -> Any:
            if isinstance(o, torch.Tensor):
                tensors[key] = o
                return tensor_summary(o, file, key)
            if isinstance(o, dict):
                return {str(k): walk(v, f"{key}/{k}" if key else str(k)) for k, v in o.items()}
            if isinstance(o, (list, tuple)):
                return [walk(v, f"{key}/{i}") for i, v in enumerate(o)]
            return o

        summary = walk(ck, "")
        if file is not None:
            (self.out / rel).parent.mkdir(parents=True, exist_ok=True)
            torch.save({k: v.detach().cpu().clone() for k, v in tensors.items()}, self.out / rel)
        return clean(summary, self.subs)

    def folder(self, root: Path, prefix: str, stage: str, keep_values: bool = True) -> dict[str, Any]:
        """Every recorded file (:data:`RUN_FILES`) under the run folder ``root``, keyed ``prefix/relpath``."""
        items: dict[str, Any] = {}
        for p in sorted(x for x in root.rglob("*") if x.is_file()):
            rel = p.relative_to(root).as_posix()

            def matches(kind: str, rel: str = rel, name: str = p.name) -> bool:
                return any(fnmatch.fnmatch(rel, pat) or fnmatch.fnmatch(name, pat) for pat in RUN_FILES[kind])

            if matches("skip"):
                continue
            key = f"{prefix}/{rel}"
            if matches("checkpoint"):
                items[key] = self.checkpoint(p, stage, key, keep_values)
            elif matches("json"):
                items[key] = self.read_json(p)
            elif matches("jsonl"):
                items[key] = self.read_jsonl(p)
            elif matches("yaml"):
                import yaml

                items[key] = clean(yaml.safe_load(p.read_text()), self.subs)
        return items

    def dataset(self, root: Path, detail: bool) -> dict[str, Any]:
        """A dataset folder: ``dataset.json`` (cleaned) and the sha256 of every other file (its card
        aside: it carries the date) -- each file's (``detail``) or one digest per folder."""
        files = sorted(p for p in root.rglob("*") if p.is_file() and p.name not in ("dataset.json", "CARD.md"))
        out: dict[str, Any] = {}
        if (root / "dataset.json").exists():
            out["dataset.json"] = self.read_json(root / "dataset.json")
        hashes = {p.relative_to(root).as_posix(): sha256_file(p) for p in files}
        if detail:
            out["files"] = hashes
        else:
            groups: dict[str, list[str]] = {}
            for rel, h in hashes.items():
                groups.setdefault(rel.rsplit("/", 1)[0] if "/" in rel else ".", []).append(f"{rel} {h}")
            out["digests"] = {
                g: {"files": len(v), "sha256": hashlib.sha256("\n".join(v).encode()).hexdigest()}
                for g, v in sorted(groups.items())
            }
        return out

    def eval_file(self, out: str) -> dict[str, Any]:
        """The one ``eval_*.json`` that ``nvsm eval --out OUT`` wrote."""
        found = sorted((self.work / out).glob("eval_*.json"))
        if len(found) != 1:
            raise RuntimeError(f"{out}: expected one eval_*.json, found {[p.name for p in found]}")
        return self.read_json(found[0])


# --------------------------------------------------------------------------------------- stages


def _train_nemo(ws: Workspace, out: str, epochs: list[int]) -> Path:
    """Train the tiny NeMo run into ``out``, in pieces up to each of ``epochs`` (one call: uninterrupted)."""
    data = ws.data("tiny-car")
    base = list(Commands.NEMO)
    i = base.index("--epochs")
    for e in epochs:
        base[i + 1] = str(e)
        ws.nvsm(Commands.train("nemo", out, data, *base))
    return ws.work / out


def _nemo_whole(ws: Workspace) -> Path:
    epochs = int(Commands.NEMO[Commands.NEMO.index("--epochs") + 1])
    return ws.once("runs/nemo", lambda: _train_nemo(ws, "runs/nemo", [epochs]))


def _evals(ws: Workspace, run: str, data: str, name: str) -> dict[str, Any]:
    items = {}
    for variant in Commands.EVALS:
        out = f"evals/{name}/{variant}"
        ws.nvsm(Commands.eval(run, data, out, variant))
        items[f"eval/{variant}"] = ws.eval_file(out)
    return items


def stage_nemo(ws: Workspace) -> dict[str, Any]:
    run = _nemo_whole(ws)
    items = {"data/tiny-car": ws.dataset(ws.work / "data" / "tiny-car", detail=True)}
    items.update(ws.folder(run, "run", "nemo"))
    items.update(_evals(ws, "runs/nemo", "tiny-car", "nemo"))
    items.update(api_items(ws, run, "tiny-car"))
    return items


def api_items(ws: Workspace, run: Path, data: str) -> dict[str, Any]:
    """The public Python API on a run: ``load_run(...).predict`` on two test images (no box, then a
    box) and ``nvsm.evaluate`` of the first 4 test images with 5 refinement steps."""
    import torch

    torch.set_num_threads(1)
    import nvsm

    loaded = nvsm.load_run(run)
    test = sorted((ws.work / "data" / data / "car" / "test" / "images").glob("*.jpg"))[:2]
    preds = loaded.predict([str(p) for p in test], box=[None, (10.0, 8.0, 150.0, 60.0)])
    res = nvsm.evaluate(loaded, ws.work / "data" / data, "test", limit=4, steps=5, progress=False)
    return {
        "api/predict": clean([{"image": p.name, **r.to_dict()} for p, r in zip(test, preds)], ws.subs),
        "api/evaluate": clean(res, ws.subs),
    }


def _tensor_hashes(o: Any, out: dict[str, str] | None = None, key: str = "") -> dict[str, str]:
    """``{path: sha256}`` of every tensor summary in a recorded checkpoint."""
    out = {} if out is None else out
    if isinstance(o, dict) and "__tensor__" in o:
        out[key] = o["sha256"]
    elif isinstance(o, dict):
        for k, v in o.items():
            _tensor_hashes(v, out, f"{key}/{k}")
    elif isinstance(o, list):
        for i, v in enumerate(o):
            _tensor_hashes(v, out, f"{key}/{i}")
    return out


def _same_tensors(a: dict[str, Any], b: dict[str, Any]) -> bool:
    return _tensor_hashes(a) == _tensor_hashes(b)


def stage_nemo_resume(ws: Workspace) -> dict[str, Any]:
    whole = _nemo_whole(ws)
    epochs = int(Commands.NEMO[Commands.NEMO.index("--epochs") + 1])
    pieces = _train_nemo(ws, "runs/nemo-pieces", [1, epochs])
    items = ws.folder(pieces, "run", "nemo-resume")
    ref = ws.folder(whole, "whole", "nemo-resume", keep_values=False)
    items["equals_uninterrupted"] = {
        "log.jsonl": items["run/log.jsonl"] == ref["whole/log.jsonl"],
        "model.pt": _same_tensors(items["run/model.pt"], ref["whole/model.pt"]),
    }
    return items


def _train_nvsm(ws: Workspace, variant: str, out: str, rounds: list[int] | None = None) -> Path:
    data = ws.data("tiny-car")
    base = [*Commands.NVSM, *Commands.NVSM_VARIANTS[variant]]
    i = base.index("--rounds")
    for r in rounds or [int(base[i + 1])]:
        base[i + 1] = str(r)
        ws.nvsm(Commands.train("nvsm", out, data, *base))
    return ws.work / out


def _nvsm_stage(variant: str) -> Callable[[Workspace], dict[str, Any]]:
    def stage(ws: Workspace) -> dict[str, Any]:
        out = f"runs/{variant}"
        run = ws.once(out, lambda: _train_nvsm(ws, variant, out))
        items = ws.folder(run, "run", variant)
        items.update(_evals(ws, out, "tiny-car", variant))
        return items

    stage.__doc__ = f"NVSM variant {variant!r} (:attr:`Commands.NVSM_VARIANTS`)."
    return stage


def stage_nvsm_resume(ws: Workspace) -> dict[str, Any]:
    whole = ws.once("runs/nvsm", lambda: _train_nvsm(ws, "nvsm", "runs/nvsm"))
    rounds = int(Commands.NVSM[Commands.NVSM.index("--rounds") + 1])
    pieces = _train_nvsm(ws, "nvsm", "runs/nvsm-pieces", list(range(1, rounds + 1)))
    items = ws.folder(pieces, "run", "nvsm-resume")
    ref = ws.folder(whole, "whole", "nvsm-resume", keep_values=False)
    items["equals_uninterrupted"] = {
        "em_log.jsonl": items["run/em_log.jsonl"] == ref["whole/em_log.jsonl"],
        "rounds": all(
            items.get(k.replace("whole/", "run/", 1)) == v for k, v in ref.items() if k.startswith("whole/rounds/")
        )
        and all(k.replace("run/", "whole/", 1) in ref for k in items if k.startswith("run/rounds/")),
        "model.pt": _same_tensors(items["run/model.pt"], ref["whole/model.pt"]),
    }
    return items


def stage_anchors(ws: Workspace) -> dict[str, Any]:
    data = ws.data("tiny-car")
    ws.nvsm(Commands.train("anchors", "runs/anchors", data, *Commands.ANCHORS))
    items = ws.folder(ws.work / "runs" / "anchors", "run", "anchors")
    items.update(_evals(ws, "runs/anchors", data, "anchors"))
    return items


def _bench(ws: Workspace, name: str, methods: list[str], keep_values: bool) -> dict[str, Any]:
    import yaml

    data = ws.data("tiny-car-boat")
    profile = Commands.bench_profile(name, methods)
    assert profile["data"] == f"data/{data}"
    cfg = ws.work / f"{name}.yaml"
    cfg.write_text(yaml.safe_dump(profile, sort_keys=False))
    out = f"runs/{name}"
    ws.nvsm(Commands.bench(cfg.name, out))
    items = {"data/tiny-car-boat": ws.dataset(ws.work / "data" / data, detail=True)}
    items.update(ws.folder(ws.work / out, "bench", name, keep_values))
    return items


def stage_classifiers(ws: Workspace) -> dict[str, Any]:
    return _bench(ws, "golden-classifiers", ["spec", "gene"], keep_values=True)


def stage_bench(ws: Workspace) -> dict[str, Any]:
    items = _bench(ws, "golden-bench", ["spec", "gene", "nemo", "nvsm"], keep_values=False)
    tables = ws.work / "runs" / "golden-bench" / "tables.md"
    items["bench/tables.md"] = table_lines(clean(tables.read_text().splitlines(), ws.subs))
    return items


def table_lines(lines: list[str]) -> list[str]:
    """A markdown page's lines without those of :data:`VOLATILE_LINE`."""
    return [x for x in lines if not VOLATILE_LINE.search(x)]


def _datasets(ws: Workspace, exclude: tuple[str, ...] = ()) -> dict[str, Any]:
    """Every dataset the demos built in ``data/`` (a digest per folder)."""
    return {
        f"data/{p.name}": ws.dataset(p, detail=False)
        for p in sorted((ws.work / "data").iterdir())
        if p.is_dir() and p.name not in exclude
    }


def stage_demo(ws: Workspace) -> dict[str, Any]:
    ws.nvsm(Commands.DEMO)
    return {**_datasets(ws), **ws.folder(ws.work / "runs" / "demo", "demo", "demo", keep_values=False)}


def stage_demo_real(ws: Workspace) -> dict[str, Any]:
    if ws.shared is None or not ws.shared.is_dir():
        raise RuntimeError(f"demo-real needs the shared data folder: --shared DIR or $NVSM_SHARED ({DEFAULT_SHARED})")
    ws.nvsm(Commands.DEMO_REAL)
    return {**_datasets(ws), **ws.folder(ws.work / "runs" / "demo-real", "demo-real", "demo-real", keep_values=False)}


STAGES: dict[str, Callable[[Workspace], dict[str, Any]]] = {
    "nemo": stage_nemo,
    "nemo-resume": stage_nemo_resume,
    **{v: _nvsm_stage(v) for v in Commands.NVSM_VARIANTS},
    "nvsm-resume": stage_nvsm_resume,
    "anchors": stage_anchors,
    "classifiers": stage_classifiers,
    "bench": stage_bench,
    "demo": stage_demo,
    "demo-real": stage_demo_real,
}
GROUPS = {"fast": [s for s in STAGES if not s.startswith("demo")], "slow": ["demo", "demo-real"]}
ISOLATED = ("demo", "demo-real")
"""Stages run in a working folder of their own (they build their data under fixed names)."""


def parse_only(text: str | None, default: list[str]) -> list[str]:
    if not text:
        return default
    names: list[str] = []
    for part in (x.strip() for x in text.split(",") if x.strip()):
        for n in GROUPS.get(part, [part]):
            if n not in STAGES:
                raise SystemExit(f"--only: unknown stage {n!r} (stages: {', '.join(STAGES)}; groups: fast, slow)")
            if n not in names:
                names.append(n)
    return names


def git_state() -> dict[str, Any]:
    def git(*a: str) -> str:
        r = subprocess.run(["git", *a], cwd=REPO, capture_output=True, text=True)
        return r.stdout.strip() if r.returncode == 0 else ""

    src = nvsm_source()
    return {
        "commit": git("rev-parse", "HEAD"),
        "dirty_src": bool(git("status", "--porcelain", "--", "src")),
        "nvsm_source": str(src),
    }


def record(out: Path, stages: list[str], shared: Path | None, work_root: Path | None = None) -> dict[str, str]:
    """Run ``stages`` and write ``out/<stage>.json`` and ``out/manifest.json``; returns the stages
    that failed (name -> error). ``work_root``: keep the working folders there (else temporary)."""
    import torch

    torch.set_num_threads(1)
    out.mkdir(parents=True, exist_ok=True)
    manifest_path = out / "manifest.json"
    manifest = json.loads(manifest_path.read_text()) if manifest_path.exists() else {"stages": {}}
    manifest.update(
        format=FORMAT,
        git=git_state(),
        python=platform.python_version(),
        torch=torch.__version__,
        platform=platform.platform(),
    )
    failed: dict[str, str] = {}
    with tempfile.TemporaryDirectory(prefix="golden-") as tmp:
        base = Path(work_root) if work_root is not None else Path(tmp)
        shared_ws: Workspace | None = None
        for name in stages:
            if name in ISOLATED or shared_ws is None:
                work = base / ("work" if name not in ISOLATED else f"work-{name}")
                if work.exists():
                    shutil.rmtree(work)
                work.mkdir(parents=True)
                ws = Workspace(work, out, shared)
                if name not in ISOLATED:
                    shared_ws = ws
            else:
                ws = shared_ws
            shutil.rmtree(out / "tensors" / name, ignore_errors=True)
            t = time.perf_counter()
            log.info("stage %s ...", name)
            try:
                items = STAGES[name](ws)
            except Exception as exc:  # a stage that fails is reported, the others still run
                log.error("stage %s failed: %s", name, exc)
                failed[name] = str(exc)
                continue
            secs = time.perf_counter() - t
            (out / f"{name}.json").write_text(json.dumps({"stage": name, "items": items}, indent=1, sort_keys=True))
            manifest["stages"][name] = {
                "seconds": round(secs, 1),
                "items": len(items),
                "commit": manifest["git"]["commit"],
            }
            manifest_path.write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
            log.info("stage %s: %d items in %.0f s", name, len(items), secs)
    return failed


# ---------------------------------------------------------------------------------- comparing


@dataclass
class Diff:
    """The differences of one stage."""

    values: int = 0
    differing: list[tuple[str, str]] = field(default_factory=list)
    extra: list[str] = field(default_factory=list)
    max_abs: float = 0.0


class Comparer:
    """Value-by-value comparison of two recordings (``old``, ``new``: their folders)."""

    def __init__(self, old: Path, new: Path, atol: float, ignore: list[str]):
        self.old, self.new, self.atol, self.ignore = old, new, atol, ignore
        self._files: dict[Path, Any] = {}

    def tensor(self, root: Path, s: dict[str, Any]):
        if "file" not in s or not (root / s["file"]).exists():
            return None
        p = root / s["file"]
        if p not in self._files:
            import torch

            self._files[p] = torch.load(p, map_location="cpu", weights_only=True)
        return self._files[p].get(s["key"])

    def ignored(self, path: str) -> bool:
        return any(fnmatch.fnmatch(path, g) for g in self.ignore)

    def number(self, a: float, b: float, path: str, d: Diff) -> None:
        if a == b or (isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b)):
            return
        delta = abs(float(a) - float(b))
        d.max_abs = max(d.max_abs, delta) if not math.isnan(delta) else math.inf
        if not delta <= self.atol:
            d.differing.append((path, f"{a!r} -> {b!r}"))

    def tensors(self, a: dict[str, Any], b: dict[str, Any], path: str, d: Diff) -> None:
        if a["__tensor__"] != b["__tensor__"]:
            d.differing.append((path, f"dtype/shape {a['__tensor__']} -> {b['__tensor__']}"))
            return
        if a["sha256"] == b["sha256"]:
            return
        ta, tb = self.tensor(self.old, a), self.tensor(self.new, b)
        if ta is not None and tb is not None:
            delta = float((ta.double() - tb.double()).abs().max()) if ta.numel() else 0.0
            how = f"max abs diff {delta:.3g}"
        else:
            delta = abs(a.get("sum", 0.0) - b.get("sum", 0.0))
            how = f"sum {a.get('sum')!r} -> {b.get('sum')!r}"
        d.max_abs = max(d.max_abs, delta) if not math.isnan(delta) else math.inf
        if self.atol == 0 or not delta <= self.atol:  # atol 0: other bits are a difference, even -0.0
            d.differing.append((path, how))

    def walk(self, a: Any, b: Any, path: str, d: Diff) -> None:
        if self.ignored(path):
            return
        if isinstance(a, dict) and "__tensor__" in a:
            d.values += 1
            if isinstance(b, dict) and "__tensor__" in b:
                self.tensors(a, b, path, d)
            else:
                d.differing.append((path, "a tensor, now not one"))
            return
        if isinstance(a, dict):
            if not isinstance(b, dict):
                d.values += 1
                d.differing.append((path, f"a mapping, now {type(b).__name__}"))
                return
            join = "" if path.endswith(":") else "/"
            for k in a:
                sub = f"{path}{join}{k}"
                if k not in b:
                    d.values += 1
                    if not self.ignored(sub):
                        d.differing.append((sub, "missing"))
                else:
                    self.walk(a[k], b[k], sub, d)
            d.extra += [f"{path}{join}{k}" for k in b if k not in a and not self.ignored(f"{path}{join}{k}")]
            return
        if isinstance(a, list):
            if not isinstance(b, list):
                d.values += 1
                d.differing.append((path, f"a list, now {type(b).__name__}"))
                return
            if len(a) != len(b):
                d.differing.append((path, f"length {len(a)} -> {len(b)}"))
            for i, (x, y) in enumerate(zip(a, b)):
                self.walk(x, y, f"{path}/{i}", d)
            return
        d.values += 1
        numbers = (int, float)
        if isinstance(a, numbers) and isinstance(b, numbers) and not isinstance(a, bool) and not isinstance(b, bool):
            self.number(a, b, path, d)
        elif a != b or type(a) is not type(b):
            d.differing.append((path, f"{_short(a)} -> {_short(b)}"))

    def stage(self, name: str) -> Diff:
        a = json.loads((self.old / f"{name}.json").read_text())["items"]
        b = json.loads((self.new / f"{name}.json").read_text())["items"]
        d = Diff()
        self.walk(a, b, name + ":", d)
        return d


def _short(v: Any, n: int = 60) -> str:
    s = json.dumps(v) if not isinstance(v, str) else repr(v)
    return s if len(s) <= n else s[: n - 3] + "..."


def compare(
    old: Path,
    stages: list[str],
    atol: float,
    keep: Path | None,
    ignore: list[str],
    shared: Path | None,
    against: Path | None = None,
) -> int:
    """Re-run ``stages`` into ``keep`` (or a temporary folder) -- or take the recording ``against`` --,
    compare with ``old``, print the table; returns the exit status (0: no difference)."""
    with tempfile.TemporaryDirectory(prefix="golden-compare-") as tmp:
        new = against or keep or Path(tmp) / "new"
        work = (keep / "work") if keep is not None else Path(tmp) / "work"
        t0 = time.perf_counter()
        if against is None:
            failed = record(new, stages, shared, work_root=work)
        else:
            failed = {s: "not in --against" for s in stages if not (against / f"{s}.json").exists()}
        secs = json.loads((new / "manifest.json").read_text())["stages"] if (new / "manifest.json").exists() else {}
        cmp = Comparer(old, new, atol, ignore)
        rows, bad = [], bool(failed)
        for name in stages:
            if name in failed:
                rows.append((name, "-", "-", "FAILED", "-", failed[name].splitlines()[0][:100]))
                continue
            d = cmp.stage(name)
            bad |= bool(d.differing)
            what = "; ".join(f"{p} {w}" for p, w in d.differing[:3])
            if len(d.differing) > 3:
                what += f"; ... {len(d.differing) - 3} more"
            if d.extra:
                what += (" | " if what else "") + f"new only: {len(d.extra)} ({', '.join(d.extra[:2])}...)"
            rows.append(
                (
                    name,
                    str(d.values),
                    f"{secs.get(name, {}).get('seconds', '-')}",
                    "identical" if not d.differing else f"{len(d.differing)} differ",
                    f"{d.max_abs:.3g}",
                    what or "-",
                )
            )
            if d.differing:
                log.info("%s: every difference:\n%s", name, "\n".join(f"  {p}: {w}" for p, w in d.differing))
        head = ("stage", "values", "seconds", "result", "max abs diff", "what differs")
        widths = [max(len(r[i]) for r in [head, *rows]) for i in range(5)]
        print(" | ".join(h.ljust(w) for h, w in zip(head, widths)) + " | " + head[5])
        print("-|-".join("-" * w for w in widths) + "-|-" + "-" * 12)
        for r in rows:
            print(" | ".join(c.ljust(w) for c, w in zip(r, widths)) + " | " + r[5])
        print(f"{'DIFFERENT' if bad else 'IDENTICAL'} ({time.perf_counter() - t0:.0f} s; reference {old})")
        return 1 if bad else 0


# --------------------------------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("-v", "--verbose", action="store_true")
    sub = ap.add_subparsers(dest="command", required=True)
    for name in ("record", "compare"):
        p = sub.add_parser(name, help="record golden outputs" if name == "record" else "re-run and compare")
        p.add_argument("outdir", type=Path, help="the recording's folder")
        p.add_argument("--only", default=None, help="comma-separated stages or groups (fast, slow)")
        p.add_argument("--shared", type=Path, default=DEFAULT_SHARED, help="the shared data (demo-real)")
        if name == "record":
            p.add_argument("--keep-work", type=Path, default=None, help="keep the working folders here")
        else:
            p.add_argument("--atol", type=float, default=0.0, help="largest absolute difference accepted")
            p.add_argument("--keep", type=Path, default=None, help="keep the new recording (and its work) here")
            p.add_argument("--ignore", nargs="+", default=[], metavar="GLOB", help="leave out these value paths")
            p.add_argument(
                "--against", type=Path, default=None, metavar="DIR", help="compare with this recording, no re-run"
            )
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format="%(asctime)s %(message)s")
    os.environ.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")  # before torch is imported, for the API calls
    shared = args.shared if args.shared is not None and args.shared.is_dir() else None
    src = nvsm_source()
    log.info("code under test: %s", src)
    if src != REPO / "src":
        log.warning("the code under test (%s) is not this script's tree (%s/src)", src, REPO)
    if args.command == "record":
        failed = record(args.outdir, parse_only(args.only, list(STAGES)), shared, args.keep_work)
        for name, err in failed.items():
            print(f"stage {name} FAILED: {err}")
        return 1 if failed else 0
    recorded = [s for s in STAGES if (args.outdir / f"{s}.json").exists()]
    if not recorded:
        raise SystemExit(f"{args.outdir}: no recorded stage (run `record` first)")
    stages = parse_only(args.only, recorded)
    missing = [s for s in stages if s not in recorded]
    if missing:
        raise SystemExit(f"{args.outdir}: stages {missing} were not recorded")
    if args.keep is not None and args.keep.resolve() == args.outdir.resolve():
        raise SystemExit("--keep: choose another folder than the recording's")
    return compare(args.outdir, stages, args.atol, args.keep, args.ignore, shared, args.against)


if __name__ == "__main__":
    sys.exit(main())
