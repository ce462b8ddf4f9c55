"""End to end on a tiny procedural dataset with a randomly initialised backbone (fast, offline), and one
test that training learns, with the offline ImageNet weights."""

import json
import statistics

import numpy as np
import pytest
import torch

from common import tiny_train_config
from nvsm.cli import main
from nvsm.data.format import Dataset
from nvsm.evaluation import evaluate
from nvsm.geometry import pose_error, project_points
from nvsm.mesh import vertex_visibility
from nvsm.model import PoseModel
from nvsm.pose import PoseConfig
from nvsm.train import train


def cfg(data, **kw):
    return tiny_train_config(data, **{"epochs": 1, "batch_size": 6, **kw})


@pytest.mark.slow
def test_train_resume_eval_predict(tiny_data, tmp_path):
    run = train(cfg(tiny_data), tmp_path / "run", progress=False)
    for f in ("config.json", "checkpoint.pt", "model.pt", "log.jsonl"):
        assert (run / f).exists()
    conf = json.loads((run / "config.json").read_text())
    assert conf["train"]["method"] == "nemo" and conf["n_images"] == 12
    # resume: a second call with more epochs continues at epoch 2
    train(cfg(tiny_data, epochs=2), run, progress=False)
    rows = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == [1, 2]
    # checkpoints may lag the per-epoch log: a resume drops the log rows of the epochs it redoes
    with (run / "log.jsonl").open("a") as fh:
        fh.write(
            json.dumps({"epoch": 3, "loss": 0.0}) + "\n"
        )  # as if stopped after logging epoch 3, before its checkpoint
    train(cfg(tiny_data, epochs=3), run, progress=False)
    rows = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in rows] == [1, 2, 3] and rows[-1]["loss"] != 0.0
    # a different configuration in the same folder is refused
    with pytest.raises(ValueError, match="different configuration"):
        train(cfg(tiny_data, epochs=3, lr=1e-3), run, progress=False)
    model, ck = PoseModel.load(run / "model.pt", method="nemo", category="car")
    assert int(model.clutter.filled) > 0 and model.memory.count.sum() > 0
    with pytest.raises(ValueError, match="category"):
        PoseModel.load(run / "model.pt", category="boat")
    with pytest.raises(ValueError, match="nvsm"):
        PoseModel.load(run / "model.pt", method="nvsm")
    split = Dataset(tiny_data).split("car", "test")
    res = evaluate(model, split, PoseConfig(steps=2, backend="torch"), progress=False)
    assert res["n_images"] == 12 and set(res["by_occlusion"]) == {"L0", "L1", "L2", "L3"} and not res["failed"]
    check_metrics_follow_predictions(res, split)
    # test-time mirroring (PoseConfig.flip_test): the same records, recorded in the metrics' pose_config
    res_f = evaluate(model, split, PoseConfig(steps=2, backend="torch", flip_test=True), progress=False)
    assert res_f["pose_config"]["flip_test"] and not res["pose_config"]["flip_test"]
    check_metrics_follow_predictions(res_f, split)
    # the commands
    assert main(["eval", "--run", str(run), "--data", str(tiny_data), "--steps", "2", "--no-progress"]) == 0
    assert any(p.name.startswith("eval_") and p.suffix == ".json" for p in run.iterdir())
    img = split.image_path(split.records[0])
    bad = tmp_path / "bad.jpg"
    bad.write_text("not an image")
    assert (
        main(["predict", "--run", str(run), str(img), str(bad), "--viz", str(tmp_path / "viz")]) == 1
    )  # one bad image reported
    assert (tmp_path / "viz" / f"{img.stem}_pose.png").exists()


def check_metrics_follow_predictions(res, split):
    """The metrics of an evaluation are those of its per-image predictions, each prediction's error is
    the rotation error of its pose against its own record's ground truth, and the records come in order."""
    assert [p["id"] for p in res["predictions"]] == [r.id for r in split.records]
    pred = torch.tensor([p["pose"] for p in res["predictions"]], dtype=torch.float64)
    gt = torch.tensor([r.pose for r in split.records], dtype=torch.float64)
    err = torch.rad2deg(pose_error(pred, gt))
    logged = torch.tensor([p["error_deg"] for p in res["predictions"]], dtype=torch.float64)
    assert torch.allclose(err, logged, atol=1e-4)
    for name, m in [("overall", res["overall"])] + [(k, v) for k, v in res["by_occlusion"].items()]:
        sel = [i for i, r in enumerate(split.records) if name == "overall" or f"L{r.occlusion_level}" == name]
        e = err[sel]
        assert m["n"] == len(sel)
        assert m["acc_pi_6"] == pytest.approx(float((e < 30.0).double().mean()))
        assert m["acc_pi_18"] == pytest.approx(float((e < 10.0).double().mean()))
        assert m["median_error_deg"] == pytest.approx(statistics.median(e.tolist()))


def test_bad_inputs(tiny_data, tmp_path):
    with pytest.raises(ValueError, match="category"):
        train(cfg(tiny_data, category="boat"), tmp_path / "r", progress=False)
    with pytest.raises(ValueError, match="shots"):
        train(cfg(tiny_data, shots=50), tmp_path / "r2", progress=False)
    assert main(["eval", "--run", str(tmp_path / "nothing"), "--data", str(tiny_data)]) == 2


@torch.no_grad()
def vertex_accuracy(model: PoseModel, split, records) -> float:
    """The fraction of visible vertices whose best-matching feature cell (the cell whose feature is most
    similar to the vertex's learned feature, NeMo's training target) lies within one cell of the cell the
    vertex projects to, over ``records``. Chance, for one cell of slack on an 8 x 21 grid: about 9/168."""
    model.eval()
    x = torch.stack(
        [torch.from_numpy(np.asarray(split.load_image(r), dtype=np.float32) / 255.0).permute(2, 0, 1) for r in records]
    )
    fmap = model.features(x)
    b, d, h, w = fmap.shape
    poses = torch.tensor([r.pose for r in records], dtype=torch.float64)
    cam = model.crop_camera(torch.tensor([r.principal for r in records], dtype=torch.float64))
    uv, _ = project_points(model.vertices.double(), poses, cam)
    visible = vertex_visibility(model.mesh, poses, cam, backend="torch")
    best = torch.einsum("vd,bdn->bvn", model.memory.features, fmap.reshape(b, d, h * w)).argmax(-1)  # (B, V)
    found = torch.stack([best % w, best // w], -1)
    hit = ((found - torch.floor(uv / model.stride)).abs().amax(-1) <= 1) & visible
    return float(hit.sum() / visible.sum())


@pytest.mark.slow
def test_training_learns_vertex_features(tiny_data, tmp_path):
    """NeMo training with the offline ImageNet weights (EfficientNet-Lite0 from the PyPI package) on the
    tiny rendered data: the trained model finds its vertices in its training images and in the test images
    of other car instances far more often than an untrained model (random weights, or ImageNet weights with
    an untrained head and vertex bank), which are at chance.

    Budget: the trunk is frozen (``freeze_stages=7``: decoder, head and vertex bank learn) for 8 epochs of
    2 steps (about 50 s on the shared 2-core machine under load). Measured there (training seed 0, data seed 1):
    vertex accuracy 0.46 on the 12 training images and 0.16 on the 12 test images (all occlusion levels),
    against 0.03 (random weights) and 0.05 (ImageNet, untrained); the loss falls from 7.5 to 3.4."""
    ds = Dataset(tiny_data)
    train_split, test_split = ds.split("car", "train"), ds.split("car", "test")
    run = train(
        cfg(tiny_data, pretrained=True, epochs=8, dim=32, lr=3e-3, freeze_stages=7, clutter_size=256, bg_per_image=8),
        tmp_path / "run",
        progress=False,
    )
    losses = [json.loads(x)["loss"] for x in (run / "log.jsonl").read_text().splitlines()]
    assert len(losses) == 8 and losses[-1] < 0.6 * losses[0]  # the contrastive loss falls
    trained, _ = PoseModel.load(run / "model.pt")
    assert trained.config.backbone == "effnet-lite0"
    untrained = {
        "random weights": PoseModel(trained.config, pretrained=False),
        "ImageNet, untrained": PoseModel(trained.config, pretrained=True),
    }
    chance = 9 / (trained.config.crop_size[0] // 8 * trained.config.crop_size[1] // 8)
    for split in (train_split, test_split):
        acc = vertex_accuracy(trained, split, split.records)
        base = {k: vertex_accuracy(m, split, split.records) for k, m in untrained.items()}
        assert all(b < 2 * chance for b in base.values()), (split.name, base)
        # well above: the training images' vertices 5 times as often as untrained, held-out instances twice
        factor = 5.0 if split.name == "train" else 2.0
        assert acc > factor * max(base.values()) and acc > factor * chance, (split.name, acc, base)


def test_freeze_whole_trunk_keeps_imagenet_features(tiny_data, tmp_path):
    """freeze_stages=-1: the trunk's weights and BatchNorm statistics stay as built (so its features
    stay the ImageNet ones); the decoder and head train. The default (2) trains the later stages."""
    from nvsm.model import PoseModel as PM
    from nvsm.train import build_optimizer, model_config_for

    ds = Dataset(tiny_data)
    split = ds.split("car", "train")
    for stages, trunk_moves in ((-1, False), (2, True)):
        c = cfg(tiny_data, freeze_stages=stages, epochs=2)
        torch.manual_seed(0)
        model = PM(model_config_for(c, ds, split), pretrained=False)
        before = {k: v.clone() for k, v in model.backbone.state_dict().items()}
        run = train(c, tmp_path / f"run{stages}", progress=False, model=model)
        after, _ = PoseModel.load(run / "model.pt")
        st = after.backbone.state_dict()
        trunk = [k for k in before if k.startswith("body.trunk.")]
        rest = [k for k in before if not k.startswith("body.trunk.") and before[k].is_floating_point()]
        assert trunk and rest
        moved = [k for k in trunk if not torch.equal(before[k], st[k])]
        assert bool(moved) == trunk_moves, (stages, moved[:3])
        assert any(not torch.equal(before[k], st[k]) for k in rest)
    # trunk_lr_scale: a second parameter group for the trainable trunk stages at lr * scale
    model = PM(model_config_for(cfg(tiny_data), ds, split), pretrained=False)
    opt, _ = build_optimizer(model, cfg(tiny_data, trunk_lr_scale=0.1, lr=1e-3))
    assert sorted(g["lr"] for g in opt.param_groups) == pytest.approx([1e-4, 1e-3])
    n_trunk = sum(p.numel() for p in model.backbone.trunk_parameters() if p.requires_grad)
    assert sum(p.numel() for g in opt.param_groups if g["lr"] < 1e-3 for p in g["params"]) == n_trunk > 0
    with pytest.raises(ValueError, match="trunk_lr_scale"):
        cfg(tiny_data, trunk_lr_scale=0.0)
    with pytest.raises(SystemExit):
        main(
            [
                "train",
                "--data",
                str(tiny_data),
                "--category",
                "car",
                "--out",
                str(tmp_path / "bad"),
                "--freeze-stages",
                "x",
            ]
        )


@pytest.mark.slow
def test_a_resumed_run_trains_as_the_uninterrupted_one(tiny_data, tmp_path):
    # flips and background draws continue where the checkpoint left them (torch's RNG too)
    whole = train(cfg(tiny_data, epochs=3, flip=True), tmp_path / "whole", progress=False)
    train(cfg(tiny_data, epochs=1, flip=True), tmp_path / "pieces", progress=False)
    pieces = train(cfg(tiny_data, epochs=3, flip=True), tmp_path / "pieces", progress=False)
    a = torch.load(whole / "model.pt", weights_only=False)["state"]
    b = torch.load(pieces / "model.pt", weights_only=False)["state"]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    rows = [[json.loads(x)["loss"] for x in (r / "log.jsonl").read_text().splitlines()] for r in (whole, pieces)]
    assert rows[0] == rows[1]
