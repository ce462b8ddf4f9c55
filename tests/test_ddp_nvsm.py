"""NVSM over 2 gloo processes: eq. 7, the matching over the unlabelled pool and the refinement split
over the ranks (the E-step's steps, nvsm.nvsm.EStep, and the rank functions under them) give what one
process gives; ``torchrun --nproc-per-node 2 -m nvsm train --method nvsm``
picks the pseudo-labels of one process, its rank 1 writes nothing in the run folder, the run
resumes in one process and evaluates."""

import contextlib
import importlib.util
import json
import math
import os
import re
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp
import torch.nn.functional as F

import nvsm
from common import train_flags
from nvsm import dist
from nvsm.cli import main
from nvsm.geometry import Camera, make_poses
from nvsm.mesh import make_cuboid
from nvsm.nvsm import (
    Anchors,
    EStep,
    NVSMConfig,
    PseudoLabels,
    anchor_mesh_features,
    anchor_mesh_features_ranks,
    pool_match_scores,
    refine_owned,
    score_poses,
    synthesis_poses,
    train_nvsm,
)
from nvsm.render import render_features
from nvsm.train import TrainConfig
from test_estep import Maps, identity_features  # the E-step's stand-ins: feature maps as a dataset


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _worker(rank: int, world: int, port: int, job: str, out: str) -> None:
    """One rank: start the gloo group from torchrun's variables, run ``job``, save its result."""
    os.environ.update(
        {
            "RANK": str(rank),
            "LOCAL_RANK": str(rank),
            "WORLD_SIZE": str(world),
            "MASTER_ADDR": "127.0.0.1",
            "MASTER_PORT": str(port),
            "OMP_NUM_THREADS": "1",
        }
    )
    torch.set_num_threads(1)
    dist.init_from_env("cpu")
    try:
        torch.save(JOBS[job](), os.path.join(out, f"rank{rank}.pt"))
    finally:
        dist.shutdown()


def spawn(job: str, tmp_path, world: int = 2) -> list:
    """Run ``job`` on ``world`` gloo ranks; returns each rank's result."""
    mp.spawn(_worker, args=(world, free_port(), job, str(tmp_path)), nprocs=world, join=True)
    return [torch.load(tmp_path / f"rank{r}.pt", weights_only=False) for r in range(world)]


# --------------------------------------------------------------------------------- a tiny scene


def scene():
    """Mesh, crop and grid cameras, known vertex features, 3 anchors (their rendered maps) and a
    pool of 5 noisy rendered maps (5 = 3 + 2: unequal shares on 2 ranks)."""
    mesh = make_cuboid((-0.22, 0.22), (-0.5, 0.5), (0.0, 0.3), n_vertices=300)
    crop = Camera(750.0, (64, 168))
    grid = crop.for_stride(8)
    g = torch.Generator().manual_seed(0)
    w = torch.randn(3, 8, generator=g) * 3.0
    sigma = F.normalize(torch.cat([torch.sin(mesh.vertices @ w), torch.cos(mesh.vertices @ w)], 1), dim=1)

    def maps(az, noise):
        poses = make_poses(az, torch.full_like(az, 0.2), torch.zeros_like(az), 5.0)
        ren = render_features(mesh.vertices, mesh.faces, sigma, poses, grid, backend="torch")
        f = ren.features.permute(0, 3, 1, 2)
        return poses, F.normalize(f + noise * torch.randn(f.shape, generator=g), dim=1)

    a_poses, a_maps = maps(torch.tensor([0.3, 2.0, 4.1]), 0.05)
    p_poses, p_maps = maps(torch.tensor([0.5, 1.9, 3.0, 4.0, 5.5]), 0.3)
    principal = torch.tensor([[84.0, 32.0]] * 3, dtype=torch.float64)
    return mesh, crop, grid, sigma, a_poses, a_maps, principal, p_maps


def fake_refine(poses, fmaps):
    """A stand-in refinement whose result depends on each pose and its own image's map."""
    return poses + fmaps.flatten(1).sum(1, keepdim=True)


def matching_job():
    """This rank's eq. 7, pool scores and refined poses, each from its share only: through the rank
    functions, and through the E-step's steps."""
    mesh, crop, grid, _, a_poses, a_maps, principal, p_maps = scene()
    poses = torch.cat([a_poses, a_poses])  # "mirrored" copies: the flipped maps with the same poses
    sigma, seen = anchor_mesh_features_ranks(
        identity_features, Maps(a_maps), poses.double(), torch.cat([principal, principal]), mesh, crop, 8, flip=True
    )
    syn, _ = synthesis_poses(a_poses, 20.0)
    share = dist.shard(p_maps.shape[0])
    mine = p_maps[share.start : share.stop]
    scores = pool_match_scores(mesh.vertices, mesh.faces, sigma, syn, grid, mine, p_maps.shape[0])
    index = torch.tensor([0, 2, 3, 4])  # sorted, as pseudo-labels are; rank 0 owns 0-2, rank 1 3-4
    refined = refine_owned(index, syn[:4].clone(), mine, p_maps.shape[0], fake_refine)
    anchors = Anchors(Maps(a_maps), poses.double(), torch.cat([principal, principal]), flip=True)
    es = EStep(
        NVSMConfig(elevation_offsets_deg=(0.0,), refine_steps=2), mesh, crop, 8, anchors=anchors, pool=Maps(p_maps)
    )
    es_sigma, es_seen = es.anchor_features(identity_features)
    es_views, _ = es.views(a_poses, 20.0)
    es_scores = es.match(es_sigma, es_views, es.pool_features(identity_features))
    labels = PseudoLabels(index, syn[:4].clone(), torch.ones(4), torch.arange(4), 0.9)
    es_refined = es.refine(labels, es.pool_features(identity_features), es_sigma, None).poses
    return {
        "sigma": sigma,
        "seen": seen,
        "scores": scores,
        "refined": refined,
        "share": len(share),
        "estep": (es_sigma, es_seen, es_views, es_scores, es_refined),
    }


JOBS = {"matching": matching_job}


def test_sharded_matching_equals_one_process(tmp_path):
    mesh, crop, grid, _, a_poses, a_maps, principal, p_maps = scene()
    fa = torch.cat([a_maps, a_maps.flip(-1)])
    sigma, seen = anchor_mesh_features(
        fa, torch.cat([a_poses, a_poses]).double(), torch.cat([principal, principal]), mesh, crop, 8
    )
    syn, _ = synthesis_poses(a_poses, 20.0)
    scores = score_poses(mesh.vertices, mesh.faces, sigma, syn, grid, p_maps)
    refined = fake_refine(syn[:4], p_maps[[0, 2, 3, 4]])
    one = matching_job()  # no process group: the one-process path is the function on everything
    assert torch.equal(one["sigma"], sigma) and torch.equal(one["scores"], scores) and one["share"] == 5
    es_sigma, es_seen, es_views, es_scores, es_refined = one["estep"]  # the E-step's steps: the same functions
    assert torch.equal(es_sigma, sigma) and torch.equal(es_seen, seen) and torch.equal(es_views, syn)
    assert torch.equal(es_scores, scores)
    assert not torch.equal(es_refined, syn[:4])  # two render-and-compare steps moved the poses
    ranks = spawn("matching", tmp_path)
    assert [r["share"] for r in ranks] == [3, 2]
    for r in ranks:  # every rank holds the whole result, equal to one process's to float tolerance
        assert torch.equal(r["seen"], seen)
        assert torch.allclose(r["sigma"], sigma, atol=1e-6)
        assert r["scores"].shape == scores.shape == (3 * 5, 5)
        finite = torch.isfinite(scores)
        assert torch.equal(torch.isfinite(r["scores"]), finite)
        assert torch.allclose(r["scores"][finite], scores[finite], atol=1e-5)
        assert torch.equal(r["scores"].argmax(0), scores.argmax(0))
        assert torch.allclose(r["refined"], refined, atol=1e-4)
        r_sigma, r_seen, r_views, r_scores, r_refined = r["estep"]  # the E-step over the ranks: one process's
        assert torch.equal(r_seen, seen) and torch.allclose(r_sigma, sigma, atol=1e-6) and torch.equal(r_views, syn)
        assert torch.equal(torch.isfinite(r_scores), finite)
        assert torch.allclose(r_scores[finite], scores[finite], atol=1e-5)
        assert torch.allclose(r_refined, es_refined, atol=1e-4)
    assert not math.isclose(float(ranks[0]["refined"][3, 0]), float(syn[3, 0]))  # the refinement did something


def test_sharded_steps_refuse_bad_shares():
    mesh, _, grid, sigma, a_poses, _, _, p_maps = scene()
    with pytest.raises(ValueError, match="fmaps: this rank's share of the pool has 5 images, got 3"):
        pool_match_scores(mesh.vertices, mesh.faces, sigma, a_poses, grid, p_maps[:3], 5)
    for index in ([0, 5], [2, 1], [-1, 0]):
        with pytest.raises(ValueError, match="index: pseudo-labels' pool indices must be sorted"):
            refine_owned(torch.tensor(index), a_poses[:2], p_maps, 5, fake_refine)
    with pytest.raises(ValueError, match="poses"):
        refine_owned(torch.tensor([0, 1]), a_poses[:1], p_maps, 5, fake_refine)


# ------------------------------------------------------------------- torchrun -m nvsm train --method nvsm

AUDIT = textwrap.dedent(
    """
    # sitecustomize of the test's torchrun launch: every process records each write it makes under
    # NVSM_TEST_WATCH (opening for writing, renaming, removing, making folders) in NVSM_TEST_WRITES,
    # and each rank its process id in NVSM_TEST_PIDS (torchrun starts them in sessions of their own)
    import os, sys

    _root = os.path.realpath(os.environ["NVSM_TEST_WATCH"])
    _fd = os.open(os.environ["NVSM_TEST_WRITES"], os.O_WRONLY | os.O_APPEND | os.O_CREAT)
    _who = os.environ.get("RANK", "launcher")
    if "RANK" in os.environ:
        _pids = os.open(os.environ["NVSM_TEST_PIDS"], os.O_WRONLY | os.O_APPEND | os.O_CREAT)
        os.write(_pids, f"{os.getpid()}\\n".encode())
        os.close(_pids)
    _WRITE = os.O_WRONLY | os.O_RDWR | os.O_CREAT | os.O_APPEND | os.O_TRUNC

    def _inside(p):
        try:
            p = os.path.realpath(os.fsdecode(p))
        except TypeError:
            return False
        return p == _root or p.startswith(_root + os.sep)

    def _hook(event, args):
        if event == "open":
            path, mode, flags = args
            writing = any(c in (mode or "") for c in "wax+") if isinstance(mode, str) else bool((flags or 0) & _WRITE)
            paths = [path] if writing else []
        elif event in ("os.rename", "os.remove", "os.mkdir", "os.rmdir", "os.truncate", "os.link", "os.symlink"):
            paths = [a for a in args[:2] if isinstance(a, (str, bytes, os.PathLike))]
        else:
            return
        for p in paths:
            if _inside(p):
                os.write(_fd, f"{_who} {event} {os.fsdecode(p)}\\n".encode())

    sys.addaudithook(_hook)
    """
)

TINY = [
    "--category", "car", "--shots", "3", *train_flags(pretrained=True), "--steps-per-round", "2",
    "--elevation-offsets-deg", "0", "--refine-steps", "3", "--warmup-steps", "1", "--no-progress",
]  # fmt: skip
"""A tiny NVSM on the ImageNet trunk (the package's offline weights): a random trunk is so
ill-conditioned that one process with 1 or 2 threads already trains apart (docs/distributed.md)."""


def torchrun_nvsm(
    args: list[str], watch: Path, tmp_path: Path, nproc: int = 2, kill_when: Path | None = None
) -> tuple[list[str], str]:
    """``torchrun --nproc-per-node nproc -m nvsm train --method nvsm ARGS`` (this checkout's nvsm);
    returns the writes under ``watch`` its processes made (``"RANK event path"`` lines) and its
    output. With
    ``kill_when``, its processes and the launcher are killed (SIGKILL) as soon as that file exists."""
    site = tmp_path / "site"
    site.mkdir(exist_ok=True)
    (site / "sitecustomize.py").write_text(AUDIT)
    writes = tmp_path / "writes.txt"
    writes.write_text("")
    pids = tmp_path / "pids.txt"
    pids.write_text("")
    src = str(Path(nvsm.__file__).resolve().parents[1])
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(site), src, os.environ.get("PYTHONPATH", "")]),
        "OMP_NUM_THREADS": "1",
        "NVSM_TEST_WATCH": str(watch),
        "NVSM_TEST_WRITES": str(writes),
        "NVSM_TEST_PIDS": str(pids),
    }
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc-per-node={nproc}"]
    cmd += ["-m", "nvsm", "train", "--method", "nvsm", *args]
    with subprocess.Popen(
        cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True
    ) as proc:
        if kill_when is not None:
            deadline = time.monotonic() + 300
            while not kill_when.exists() and proc.poll() is None and time.monotonic() < deadline:
                time.sleep(0.05)
            for pid in [int(x) for x in pids.read_text().split()]:  # the ranks, then the launcher
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)
            os.killpg(proc.pid, signal.SIGKILL)
        out, _ = proc.communicate(timeout=300)
    if kill_when is None:
        assert proc.returncode == 0, out[-6000:]
    else:
        assert proc.returncode == -signal.SIGKILL and kill_when.exists(), out[-6000:]  # killed in the run
    return writes.read_text().splitlines(), out


def pseudo_labels(run: Path, rnd: int) -> list[dict]:
    return json.loads((run / "rounds" / f"round_{rnd:02d}.json").read_text())["pseudo_labels"]


def label_spread(a: list[dict], b: list[dict], robust: bool = False) -> tuple[float, float]:
    """How far two runs' pseudo-labels differ, which must be of the same images in the same order:
    ``(poses, scores)``, the largest difference (radians, score units); with ``robust``, the poses'
    median difference instead of their largest (one refinement may settle in another optimum of
    equal score)."""
    assert [p["id"] for p in a] == [p["id"] for p in b] and a
    poses = (torch.tensor([p["pose"] for p in a]) - torch.tensor([p["pose"] for p in b])).abs().amax(1)
    scores = torch.tensor([p["score"] for p in a]) - torch.tensor([p["score"] for p in b])
    return float(poses.median() if robust else poses.max()), float(scores.abs().max())


ROUNDING_MARGIN = 100.0
"""How far the processes' pseudo-labels may differ from one process's, in units of how far one
process's differ between 1 and 2 threads, measured in the test: both are float rounding of one
computation in another order (the threads' reductions, the ranks' all-reduce)."""
ROUNDING_FLOOR = 1e-3
"""The least tolerance (radians, score units) where only the warm-up step's rounding separates the
runs (round 1): the ranks' reduction order gave up to 2e-5 on a loaded machine, while a bug (a rank
scoring its own shard only, another image's label) changes which images are picked, moves a score by
a hundredth or more and a pose by a tenth of a radian or more."""
TRAINED_POSE_FLOOR = 1e-2
"""The least pose tolerance (radians) after a round trained on labels that differ by rounding: the
refined poses then end about 1e-3 apart (median 1.1e-3 seen in round 2), one of them up to 0.1 rad
(another optimum of the same score), hence the median; a bug moves every pose by 1e-1 or more."""


def assert_same_pseudo_labels(a: list[dict], b: list[dict], spread: tuple[float, float], trained: bool) -> None:
    """``a`` and ``b`` pick the same images, with poses and scores within ``ROUNDING_MARGIN`` times
    the thread-count ``spread`` measured in the test, or the floors (:data:`ROUNDING_FLOOR`; for
    the poses of a round after training on the labels, ``trained``, :data:`TRAINED_POSE_FLOOR` on
    their median)."""
    poses, scores = label_spread(a, b, robust=trained)
    pose_tol = max(ROUNDING_MARGIN * spread[0], TRAINED_POSE_FLOOR if trained else ROUNDING_FLOOR)
    score_tol = max(ROUNDING_MARGIN * spread[1], ROUNDING_FLOOR)
    assert poses <= pose_tol and scores <= score_tol, (poses, pose_tol, scores, score_tol)


def assert_rank1_wrote_nothing(writes: list[str]) -> None:
    by = {w.split()[0] for w in writes}
    assert "0" in by, writes  # the audit sees rank 0's writes (config, checkpoint, rounds, model) ...
    assert "1" not in by, [w for w in writes if w.startswith("1 ")]  # ... and none of rank 1's


@pytest.mark.slow
def test_torchrun_nvsm_picks_one_process_pseudo_labels_and_resumes(tiny_data, tmp_path):
    """One process trains a warm-up step and 3 rounds; 2 processes are killed at their first
    checkpoint (after the warm-up), resume under 2 processes to round 2 and under 1 process to round
    3: each round picks one process's pseudo-labels to float rounding (benchmarks/
    ddp_nvsm_equivalence.py measures how close), rank 1 never writes in the folder, and the model
    evaluates."""
    data = ["--data", str(tiny_data), *TINY]
    one, two, threads = tmp_path / "one", tmp_path / "two", tmp_path / "threads"
    assert main(["train", "--method", "nvsm", *data, "--rounds", "3", "--out", str(one)]) == 0
    # the tolerance: how far one process's pseudo-labels move between 1 and 2 threads (float rounding)
    n = torch.get_num_threads()
    torch.set_num_threads(1 if n > 1 else 2)
    try:
        assert main(["train", "--method", "nvsm", *data, "--rounds", "3", "--out", str(threads)]) == 0
    finally:
        torch.set_num_threads(n)
    spread = {k: label_spread(pseudo_labels(threads, k), pseudo_labels(one, k), k > 1) for k in (1, 2, 3)}
    three = [*data, "--rounds", "3", "--out", str(two)]
    killed, _ = torchrun_nvsm(three, two, tmp_path, kill_when=two / "checkpoint.pt")
    assert_rank1_wrote_nothing(killed)
    assert (two / "nvsm.lock").exists() and not (two / "model.pt").exists()  # killed: its lock stays
    assert torch.load(two / "checkpoint.pt", weights_only=False)["warmed_up"]
    config = json.loads((two / "config.json").read_text())
    assert config["parallel"] == {"world_size": 2, "rank_seeds": [dist.rank_seed(0, 0), dist.rank_seed(0, 1)]}
    # resumed under the same number of processes (the killed run's lock taken over, no second warm-up)
    writes, out = torchrun_nvsm([*data, "--rounds", "2", "--out", str(two)], two, tmp_path)
    assert_rank1_wrote_nothing(writes)
    # the run's own warnings once (rank 0's), not once per rank
    assert re.search(r"WARNING nvsm\.nvsm: round \d: fewer than 7 images passed", out), out
    assert "[rank 1] nvsm.nvsm" not in out, out
    for f in ("config.json", "checkpoint.pt", "model.pt", "em_log.jsonl", "em.png", "rounds/round_02.json"):
        assert (two / f).exists(), f
    assert not (two / "nvsm.lock").exists()
    assert json.loads((two / "em_log.jsonl").read_text().splitlines()[0])["warmup_steps"] == 1
    assert_same_pseudo_labels(pseudo_labels(two, 1), pseudo_labels(one, 1), spread[1], trained=False)
    assert_same_pseudo_labels(pseudo_labels(two, 2), pseudo_labels(one, 2), spread[2], trained=True)
    # and under another number: one process
    assert main(["train", "--method", "nvsm", *data, "--rounds", "3", "--out", str(two)]) == 0
    rows = [json.loads(x) for x in (two / "em_log.jsonl").read_text().splitlines()]
    assert [r["round"] for r in rows] == [1, 2, 3] and [r.get("processes") for r in rows] == [2, 2, None]
    worst = tuple(map(max, spread[2], spread[3]))
    assert_same_pseudo_labels(pseudo_labels(two, 3), pseudo_labels(one, 3), worst, trained=True)
    assert main(["eval", "--run", str(two), "--data", str(tiny_data), "--steps", "2", "--no-progress"]) == 0


def test_nvsm_refuses_fewer_labelled_images_than_processes(tiny_data, tmp_path, monkeypatch):
    """A round may train on the labelled images alone, so NVSM needs a global batch of them per
    process (the world size is faked: the check comes before any collective)."""
    monkeypatch.setattr(dist, "world_size", lambda: 4)
    cfg = TrainConfig(data=str(tiny_data), category="car", method="nvsm", shots=3, pretrained=False, dim=16)
    with pytest.raises(ValueError, match=r"batch_size: NVSM over 4 processes .* the 3 labelled image\(s\) alone"):
        train_nvsm(cfg, NVSMConfig(rounds=1), tmp_path / "run", progress=False)
    assert not (tmp_path / "run").exists()


def test_equivalence_benchmark_compares_rounds(tmp_path):
    """benchmarks/ddp_nvsm_equivalence.py's comparison of two runs' rounds/round_XX.json."""
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "ddp_nvsm_equivalence.py"
    spec = importlib.util.spec_from_file_location("ddp_nvsm_equivalence", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)

    def write(run, rounds):
        (run / "rounds").mkdir(parents=True)
        for k, labels in enumerate(rounds, 1):
            (run / "rounds" / f"round_{k:02d}.json").write_text(json.dumps({"pseudo_labels": labels}))

    a = [
        {"id": "x", "pose": [1.0, 0.1, 0.0, 5.0], "score": 0.9},
        {"id": "y", "pose": [2.0, 0.2, 0.0, 5.0], "score": 1.0},
    ]
    b = [dict(a[0], pose=[1.0, 0.1, 0.003, 5.0]), dict(a[1], score=0.99)]
    write(tmp_path / "one", [a, a])
    write(tmp_path / "two", [b, a[:1]])
    rows = bench.compare(tmp_path / "one", tmp_path / "two", 2)
    assert rows[0] == {
        "round": 1,
        "n_pseudo": [2, 2],
        "same_images": True,
        "max_pose_diff_rad": 0.003,
        "max_score_diff": pytest.approx(0.01),
    }
    assert rows[1]["same_images"] is False and rows[1]["max_pose_diff_rad"] is None
