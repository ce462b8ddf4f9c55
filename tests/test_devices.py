"""Device placement of the pose path (issue 19, item 3): everything runs on the model's device.

On a CPU-only machine the CUDA path cannot run, so these tests check what can be checked here:

* while the estimator scores, refines and NVSM matches, nothing in nvsm's code moves a tensor to the
  CPU (``.cpu()``, ``.numpy()``) or creates one without naming its device, except on lines that say
  why (``# cpu: <reason>``); a tensor-function mode records every such call with its source line;
* every ``.cpu()`` of the pose, evaluation and prediction modules carries such a reason;
* the estimator's tensors and results live on the model's device, on every device this machine has
  (the CPU here; CUDA too where there is one);
* ``gl`` asked for with tensors off the CPU rasterises with ``torch`` there;
* the backbone's autocast is CUDA-only.

The tests marked ``cuda`` need a GPU and are skipped without one (``benchmarks/gpu_check.py`` runs
them); each compares the CUDA path with the CPU path on the same inputs. That the CPU results are
unchanged (bit for bit) by the device-generic code is what the rest of the suite checks.
"""

from __future__ import annotations

import linecache
import logging
import math
import re
import sys
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from torch.overrides import TorchFunctionMode

import nvsm
from common import tiny_train_config
from nvsm.api import load_run
from nvsm.cli import main
from nvsm.data.format import Dataset
from nvsm.devices import feature_autocast
from nvsm.evaluation import evaluate
from nvsm.geometry import make_poses, pose_error
from nvsm.mesh import CATEGORY_DIMENSIONS
from nvsm.model import ModelConfig, PoseModel
from nvsm.nvsm import NVSMConfig, azimuth_offsets, score_poses, train_nvsm
from nvsm.pose import PoseConfig
from nvsm.render import get_rasterizer, gl_available, gl_error, rasterize
from nvsm.render.raster_torch import TorchRasterizer
from nvsm.train import train, vertex_targets

SRC = Path(nvsm.__file__).parent
HAS_CUDA = torch.cuda.is_available()
DEVICES = ["cpu"] + (["cuda"] if HAS_CUDA else [])
needs_cuda = pytest.mark.skipif(not HAS_CUDA, reason="needs a CUDA GPU")

FACTORIES = {
    torch.zeros,
    torch.ones,
    torch.full,
    torch.empty,
    torch.arange,
    torch.tensor,
    torch.as_tensor,
    torch.linspace,
    torch.eye,
    torch.rand,
    torch.randn,
    torch.randint,
    torch.randperm,
}


class CpuMoves(TorchFunctionMode):
    """Records, from nvsm's own source lines only, calls that put a tensor on the CPU: ``.cpu()``,
    ``.numpy()`` and tensor factories without a ``device`` (``as_tensor`` of a tensor keeps its device
    and is not one). A line whose source says ``# cpu:`` is a stated exception and is not recorded."""

    def __init__(self) -> None:
        super().__init__()
        self.moves: list[str] = []

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        frame = sys._getframe(1)
        while frame is not None and frame.f_code.co_filename.endswith(str(Path("torch", "overrides.py"))):
            frame = frame.f_back
        path = Path(frame.f_code.co_filename) if frame is not None else None
        if path is not None and SRC in path.parents:
            what = None
            if func in (torch.Tensor.cpu, torch.Tensor.numpy):
                what = func.__name__
            elif func in FACTORIES and kwargs.get("device") is None:
                if not (func is torch.as_tensor and args and isinstance(args[0], torch.Tensor)):
                    what = f"torch.{func.__name__} without device"
            if what is not None:
                line = linecache.getline(str(path), frame.f_lineno)
                if "# cpu:" not in line:
                    self.moves.append(f"{path.relative_to(SRC)}:{frame.f_lineno}: {what}: {line.strip()}")
        return func(*args, **kwargs)


def tiny_model(device: str = "cpu") -> PoseModel:
    """A random 16-channel model with a filled clutter bank and learned-looking vertex features."""
    torch.manual_seed(0)
    logging.getLogger("nvsm.backbones").setLevel(logging.ERROR)
    cfg = ModelConfig("car", CATEGORY_DIMENSIONS["car"], (64, 168), 750.0, dim=16, n_vertices=300)
    model = PoseModel(cfg, pretrained=False).eval()
    model.memory.features.copy_(F.normalize(torch.randn_like(model.memory.features), dim=1))
    model.clutter.push(F.normalize(torch.randn(40, 16), dim=1))
    return model.to(device)


def feature_maps(model: PoseModel, n: int = 3) -> torch.Tensor:
    """``(n, 16, 8, 21)`` maps with the model's vertex features rendered at known poses (plus noise)."""
    poses = make_poses(torch.tensor([0.5, 2.0, 4.0][:n]), 0.2, 0.0, 5.0)
    frags, _, _ = rasterize(model.vertices.cpu(), model.faces.cpu(), poses, model.grid_camera(), "torch")
    lam = frags.bary
    feats = torch.einsum("pk,pkd->pd", lam, model.memory.features.cpu()[model.faces.cpu()[frags.pix_face]])
    gen = torch.Generator().manual_seed(1)
    noise = 0.05 * torch.randn(n * 8 * 21, 16, generator=gen)
    maps = torch.zeros(n * 8 * 21, 16).index_put((frags.pix,), feats) + noise
    return F.normalize(maps.reshape(n, 8, 21, 16).permute(0, 3, 1, 2), dim=1)


@pytest.mark.parametrize("init_score, flip_test", [("loss", False), ("object", False), ("loss", True)])
def test_pose_path_moves_nothing_to_the_cpu(init_score, flip_test):
    model = tiny_model()
    fm = feature_maps(model)
    with CpuMoves() as rec:
        est = model.estimator(
            PoseConfig(steps=3, starts=2, init_score=init_score, backend="torch", flip_test=flip_test)
        )
        res = est(fm, fm.flip(-1) if flip_test else None)
        est.refine(fm, res.poses, steps=2)
        score_poses(
            model.vertices, model.faces, model.memory.features, res.poses, model.grid_camera(), fm, backend="torch"
        )
        vertex_targets(model, res.poses, torch.tensor([[84.0, 32.0]] * 3, dtype=torch.float64), backend="torch")
    assert rec.moves == [], "\n".join(rec.moves)
    assert est.select_starts(est.score_grid(fm)).shape == (3, 2)


def test_the_recorder_sees_a_move():
    """The recorder is not blind: an unannotated ``.cpu()`` or device-less factory in nvsm is caught."""
    model = tiny_model()
    with CpuMoves() as rec:
        model.grid_camera()  # the camera's default principal point: an annotated CPU tensor
    assert rec.moves == []
    with CpuMoves() as rec:
        azimuth_offsets(30.0)  # builds its offsets with torch.arange on the CPU (they are moved by the caller)
    assert rec.moves and rec.moves[0].startswith("nvsm/synthesis.py:") and "arange without device" in rec.moves[0]


CHECKED = [
    "pose.py",
    "model.py",
    "train.py",
    "evaluation.py",
    "engine.py",
    "api.py",
    "predict.py",
    "mesh.py",
    "memory.py",
]


def test_every_cpu_move_of_the_pose_path_says_why():
    files = [SRC / n for n in CHECKED if n.endswith(".py")] + sorted((SRC / "render").glob("*.py"))
    files += sorted((SRC / "nvsm").glob("*.py"))
    bad = []
    for path in files:
        for i, line in enumerate(path.read_text().splitlines(), 1):
            code = line.split("#", 1)[0]
            if re.search(r"\.cpu\(\)", code) and "# cpu:" not in line:
                bad.append(f"{path.relative_to(SRC)}:{i}: {line.strip()}")
    assert bad == [], "a .cpu() without '# cpu: <reason>':\n" + "\n".join(bad)


@pytest.mark.parametrize("device", DEVICES)
def test_estimator_lives_on_the_model_device(device):
    model = tiny_model(device)
    dev = torch.device(device)
    est = model.estimator(PoseConfig(steps=2, starts=2))
    tensors = {
        "vertices": est.vertices,
        "faces": est.faces,
        "memory": est.memory,
        "clutter": est.clutter,
        "init_poses": est.init_poses,
        "grid pixels": est._init.pix,
        "grid barycentrics": est._init.bary,
        "camera principal": est.camera.principal,
    }
    assert {k: v.device.type for k, v in tensors.items()} == {k: dev.type for k in tensors}
    assert est.device.type == dev.type and model.device.type == dev.type
    res = est(feature_maps(tiny_model()))  # maps on the CPU: moved to the estimator's device
    assert {res.poses.device.type, res.confidence.device.type, res.failed.device.type} == {dev.type}
    assert res.poses.dtype == torch.float32 and res.confidence.dtype == torch.float32
    other = tiny_model().estimator(PoseConfig(steps=0), device=device)  # a CPU model, an estimator on `device`
    assert other.device.type == dev.type and other.memory.device.type == dev.type


def test_gl_off_the_cpu_rasterises_with_torch(monkeypatch, caplog):
    import nvsm.render as R

    monkeypatch.setattr(R, "_GL_OFF_CPU_WARNED", False)
    with caplog.at_level(logging.WARNING, logger="nvsm.render"):
        assert isinstance(get_rasterizer("gl", device="meta"), TorchRasterizer)
        assert isinstance(get_rasterizer("gl", device="meta"), TorchRasterizer)
        assert isinstance(get_rasterizer("auto", device="meta"), TorchRasterizer)
    said = [r.getMessage() for r in caplog.records if "CPU tensors only" in r.getMessage()]
    assert len(said) == 1 and "'torch'" in said[0]  # once
    assert isinstance(get_rasterizer("torch", device="cpu"), TorchRasterizer)


def test_feature_autocast_is_cuda_only():
    x = torch.randn(4, 8)
    w = torch.randn(8, 8)
    with feature_autocast("cpu"):
        assert (x @ w).dtype == torch.float32
    with feature_autocast(torch.device("cpu"), enabled=True):
        assert torch.equal(x @ w, x @ w)
    assert not isinstance(feature_autocast("cuda", enabled=False), torch.autocast)
    if HAS_CUDA:
        assert isinstance(feature_autocast("cuda:0"), torch.autocast)


# ------------------------------------------------------------------------- on a GPU


@pytest.mark.cuda
@needs_cuda
def test_cuda_torch_rasteriser_matches_the_cpu():
    model = tiny_model()
    poses = make_poses(torch.linspace(0, 6.0, 24), 0.3, 0.1, 5.0)
    cam = model.crop_camera()
    f_cpu, _, _ = rasterize(model.vertices, model.faces, poses, cam, "torch")
    f_gpu, _, _ = rasterize(model.vertices.cuda(), model.faces.cuda(), poses.cuda(), cam, "torch")
    agree = (f_cpu.face_idx == f_gpu.face_idx.cpu()).double().mean()
    assert f_gpu.face_idx.is_cuda and agree > 0.999  # a pixel centre on an edge may go either way


@pytest.mark.cuda
@needs_cuda
def test_cuda_estimator_matches_the_cpu():
    cpu = tiny_model()
    fm = feature_maps(cpu)
    cfg = PoseConfig(steps=10, starts=2)
    r_cpu = cpu.estimator(cfg)(fm)
    gpu = tiny_model("cuda")
    est = gpu.estimator(cfg)
    diff = (est.score_grid(fm).cpu() - cpu.estimator(cfg).score_grid(fm)).abs()
    # a pixel centre on a face edge may be rasterised differently (one of the 168 cells: 1/168 of a loss)
    assert float((diff < 1e-4).double().mean()) > 0.9 and float(diff.max()) < 0.02
    r_gpu = est(fm.cuda())
    err = torch.rad2deg(pose_error(r_gpu.poses.cpu().double(), r_cpu.poses.double()))
    assert r_gpu.poses.is_cuda and float(err.max()) < 2.0
    assert torch.allclose(r_gpu.confidence.cpu(), r_cpu.confidence, atol=0.02)


@pytest.mark.cuda
@needs_cuda
def test_cuda_autocast_features_agree_with_float32():
    model = tiny_model("cuda")
    x = torch.rand(2, 3, 64, 160, device="cuda")
    with torch.no_grad():
        full = model.features(x).float()
        with feature_autocast("cuda"):
            half = model.features(x)
    assert half.dtype in (torch.float16, torch.float32)
    cos = (full * half.float()).sum(1)
    assert float(cos.min()) > 0.99


@pytest.mark.cuda
@needs_cuda
def test_cuda_train_evaluate_predict_end_to_end(tmp_path, request):
    """NeMo and one NVSM round trained on CUDA, evaluated there and predicting there (tiny rendered data:
    needs moderngl on EGL to build it)."""
    if not gl_available():
        pytest.skip(f"the tiny dataset is rendered with moderngl on EGL, unavailable here: {gl_error()}")
    data = request.getfixturevalue("tiny_data")
    nemo = train(tiny_train_config(data, epochs=2, device="cuda"), tmp_path / "nemo", progress=False)
    nv = train_nvsm(
        tiny_train_config(data, method="nvsm", shots=3, device="cuda"),
        NVSMConfig(rounds=1, steps_per_round=2, elevation_offsets_deg=(0.0,)),
        tmp_path / "nvsm",
        progress=False,
    )
    split = Dataset(data).split("car", "test")
    for run in (nemo, nv):
        model, _ = PoseModel.load(run / "model.pt")
        res = evaluate(model, split, PoseConfig(steps=3), device="cuda", progress=False)
        assert res["device"] == "cuda" and res["amp"] is True and model.device.type == "cuda"
        assert res["n_images"] == len(split.records) and not res["failed"]
        loaded = load_run(run)
        p = loaded.predict(split.load_image(split.records[0]), device="cuda")
        assert loaded.model.device.type == "cuda" and math.isfinite(p.azimuth) and 0.0 <= p.confidence <= 1.0


@pytest.mark.skipif(HAS_CUDA, reason="this machine has CUDA")
def test_demo_refuses_cuda_without_cuda(tmp_path, caplog):
    out = tmp_path / "demo"
    with caplog.at_level(logging.ERROR):
        assert main(["demo", "--quick", "--out", str(out), "--device", "cuda", "--no-progress"]) == 2
    assert any("--device" in r.getMessage() and "CUDA is not available" in r.getMessage() for r in caplog.records)
    with caplog.at_level(logging.ERROR):
        assert main(["demo", "--real", "--out", str(out), "--device", "cuda", "--no-progress"]) == 2
    assert any("--real runs on the CPU" in r.getMessage() for r in caplog.records)
    assert not out.exists()  # refused before any work
