"""nvsm.model: the settings' checks and round trip, the feature grid's shape and camera, and a saved
model loading back as it was (randomly initialised: no training; a trained one is in test_train.py)."""

from __future__ import annotations

import pytest
import torch

from nvsm.io import CheckpointError
from nvsm.mesh import CATEGORY_DIMENSIONS
from nvsm.model import CHECKPOINT_FORMAT, ModelConfig, PoseModel
from nvsm.version import __version__

CROP = (64, 168)


def tiny_config(**kw) -> ModelConfig:
    return ModelConfig(
        "car", CATEGORY_DIMENSIONS["car"], CROP, 750.0, **{"dim": 16, "n_vertices": 300, "clutter_size": 8, **kw}
    )


def test_config_checks_and_round_trip():
    cfg = tiny_config(imagenet_strides=[8, 16])
    assert cfg.imagenet_strides == (8, 16) and cfg.feature_dim == 16
    d = cfg.to_dict()
    assert d["crop_size"] == [64, 168] and isinstance(d["cuboid_ranges"][0], list)
    assert ModelConfig.from_dict(d) == cfg
    with pytest.raises(ValueError, match="feature_source: 'trained' or 'imagenet', got 'both'"):
        tiny_config(feature_source="both")
    with pytest.raises(ValueError, match="mesh: one of"):
        tiny_config(mesh="sphere")
    with pytest.raises(ValueError, match="mesh_radial: needed with mesh='car' and only then"):
        tiny_config(mesh="car")
    with pytest.raises(ValueError, match="mesh_radial"):
        tiny_config(mesh_radial=(1.0,) * 300)


def test_features_on_the_stride_8_grid():
    torch.manual_seed(0)
    model = PoseModel(tiny_config(), pretrained=False).eval()
    assert model.stride == 8 and model.memory.features.shape == (model.mesh.n_vertices, 16)
    with torch.no_grad():
        f = model.features(torch.rand(2, 3, *CROP))
    assert f.shape == (2, 16, 8, 21)
    assert torch.allclose(f.norm(dim=1), torch.ones(2, 8, 21), atol=1e-5)  # unit features
    grid = model.grid_camera()
    assert grid.image_size == (8, 21) and float(grid.focal) == pytest.approx(750.0 / 8)
    crop = model.crop_camera()
    assert crop.principal.tolist() == [84.0, 32.0]  # the crop's centre (x, y)


def test_saved_model_loads_back_and_refuses_other_runs(tmp_path):
    torch.manual_seed(0)
    model = PoseModel(tiny_config(), pretrained=False)
    model.memory.features.normal_()  # something the load must bring back
    path = tmp_path / "model.pt"
    model.save(path, "nemo", extra={"epochs_done": 3})
    back, ck = PoseModel.load(path, method="nemo", category="car")
    assert ck["format"] == CHECKPOINT_FORMAT and ck["nvsm_version"] == __version__ and ck["epochs_done"] == 3
    assert back.config == model.config
    assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), back.state_dict().values()))
    with pytest.raises(ValueError, match="a 'nemo' run, not 'nvsm'"):
        PoseModel.load(path, method="nvsm")
    with pytest.raises(ValueError, match="trained for category 'car', not 'boat'"):
        PoseModel.load(path, category="boat")
    ck = model.checkpoint("nemo")
    ck["format"] = CHECKPOINT_FORMAT + 1
    torch.save(ck, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match=f"checkpoint format {CHECKPOINT_FORMAT + 1} is not {CHECKPOINT_FORMAT}"):
        PoseModel.load(tmp_path / "other.pt")
    ck = model.checkpoint("nemo")
    ck["model_config"]["dim"] = 32  # settings the weights do not fit
    torch.save(ck, tmp_path / "unfit.pt")
    with pytest.raises(CheckpointError, match="the model's weights do not fit its settings"):
        PoseModel.load(tmp_path / "unfit.pt")
