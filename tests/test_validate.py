"""nvsm.validate: each schema check on a good value and on the wrong ones, the message naming the file,
the field and the value. (The commands that read damaged files are in test_robustness.py and
test_security_cases.py.)"""

from __future__ import annotations

import argparse
import logging
import math

import pytest
import torch

from nvsm.validate import (
    SchemaError,
    TrainingDivergedError,
    check_checkpoint,
    check_cuboid_ranges,
    check_dataset_meta,
    check_finite_loss,
    check_finite_state,
    check_model_config,
    check_record_fields,
    check_run_config,
    made_by,
    number_arg,
)
from nvsm.version import __version__

RECORD = dict(
    id="a",
    image="images/a.jpg",
    category="car",
    instance="i0",
    source="synthetic",
    principal=[84.0, 32.0],
    bbox=[0.0, 0.0, 168.0, 64.0],
    height=64,
    width=168,
)


def test_made_by_names_both_versions():
    assert made_by("0.1") == f"made by nvsm 0.1, this is {__version__}"
    assert made_by(None) == made_by("") == f"made by another nvsm version, this is {__version__}"


@pytest.mark.parametrize(
    "change, msg",
    [
        ({"principal": [1.0, float("nan")]}, r"f:3: principal must be 2 finite numbers, got \[1.0, nan\]"),
        ({"bbox": [0, 0, 1]}, r"f:3: bbox must be 4 finite numbers"),
        ({"height": 0}, r"f:3: height must be a whole number >= 1, got 0"),
        ({"width": True}, r"f:3: width must be a whole number >= 1, got True"),  # a bool is not a count
        ({"occlusion": 1.5}, r"f:3: occlusion must be null or a number in \[0, 1\], got 1.5"),
        ({"id": 3}, r"f:3: id must be a string, got 3"),
        ({"mask": 3}, r"f:3: mask must be a string or null, got 3"),
        ({"extra": []}, r"f:3: extra must be a JSON object"),
    ],
)
def test_record_fields(change, msg):
    check_record_fields(RECORD, "f:3")
    check_record_fields({**RECORD, "occlusion": 0.0, "mask": None, "occlusion_level": 2}, "f:3")
    with pytest.raises(SchemaError, match=msg):
        check_record_fields({**RECORD, **change}, "f:3")


def test_cuboid_ranges():
    assert check_cuboid_ranges([[-1, 1], (-2, 2.5), [0, 1]], "m") == ((-1.0, 1.0), (-2.0, 2.5), (0.0, 1.0))
    with pytest.raises(SchemaError, match=r"m: cuboid_ranges must be 3 \[low, high\] pairs"):
        check_cuboid_ranges([[-1, 1]], "m")
    with pytest.raises(SchemaError, match=r"m: cuboid_ranges y: low must be below high, got \[2, 2\]"):
        check_cuboid_ranges([[-1, 1], [2, 2], [0, 1]], "m")
    with pytest.raises(SchemaError, match="m: cuboid_ranges z must be 2 finite numbers"):
        check_cuboid_ranges([[-1, 1], [0, 1], [0, math.inf]], "m")


def test_dataset_meta():
    good = {"categories": {"car": {"splits": {"train": {"n": 3}}}}, "generator": {"cuboid_ranges": {}}}
    check_dataset_meta(good, "d.json")
    check_dataset_meta({}, "d.json")
    with pytest.raises(SchemaError, match=r"d.json: categories.car.splits.train must be a JSON object, got 3"):
        check_dataset_meta({"categories": {"car": {"splits": {"train": 3}}}}, "d.json")
    with pytest.raises(SchemaError, match="d.json: generator.cuboid_ranges.car: cuboid_ranges must be 3"):
        check_dataset_meta({"generator": {"cuboid_ranges": {"car": [1, 2]}}}, "d.json")


def test_model_config_leaves_out_unknown_fields_and_checks_known_ones(caplog):
    known, required = ("category", "dim", "focal", "momentum", "crop_size"), ("category",)
    d = {"category": "car", "dim": 16, "focal": 750.0, "momentum": 0.9, "crop_size": [64, 168], "new": 1}
    with caplog.at_level(logging.WARNING, logger="nvsm.validate"):
        out = check_model_config(d, "model.pt", known, required, "9.9")
    assert out == {k: v for k, v in d.items() if k != "new"}
    assert "['new'] are unknown here (made by nvsm 9.9" in caplog.text
    with pytest.raises(SchemaError, match=r"model.pt: model_config lacks \['category'\] \(made by nvsm 9.9"):
        check_model_config({"dim": 16}, "model.pt", known, required, "9.9")
    for bad, msg in (
        ({"dim": 0}, r"model_config.dim must be a whole number >= 1, got 0"),
        ({"focal": -1.0}, r"model_config.focal must be a positive finite number, got -1.0"),
        ({"momentum": 2}, r"model_config.momentum must be a number in \[0, 1\], got 2"),
        ({"crop_size": [64]}, r"model_config.crop_size must be \[height, width\], got \[64\]"),
    ):
        with pytest.raises(SchemaError, match=msg):
            check_model_config({"category": "car", **bad}, "model.pt", known, required, None)
    with pytest.raises(SchemaError, match="model_config must be a mapping, got list"):
        check_model_config([], "model.pt", known, required, None)


def test_run_config_refuses_settings_it_does_not_know():
    known = {"train": ["lr", "epochs"]}
    cfg = {"train": {"lr": 0.1}, "nvsm_version": "9.9", "anything": 1}
    assert check_run_config(cfg, "config.json", ["train", "model"], known) is cfg
    with pytest.raises(
        SchemaError, match=r"config.json: train settings \['speed'\] are unknown here \(made by nvsm 9.9"
    ):
        check_run_config({**cfg, "train": {"speed": 1}}, "config.json", ["train"], known)
    with pytest.raises(SchemaError, match="section 'model' must be a JSON object, got list"):
        check_run_config({"model": []}, "config.json", ["model"], known)
    with pytest.raises(SchemaError, match="a run configuration must be a JSON object"):
        check_run_config([], "config.json", [], known)


def checkpoint(**change):
    ck = {
        "done": 2,
        "seconds": 1.5,
        "unit": "epoch",
        "state": {"w": torch.zeros(2)},
        "optimizer": {},
        "torch_rng": torch.get_rng_state(),
    }
    return {**ck, **change}


def test_checkpoint_entries():
    check_checkpoint(checkpoint(), "ck.pt", "epoch")
    for change, msg in (
        ({"done": -1}, "done must be a whole number >= 0"),
        ({"seconds": float("nan")}, "seconds must be a finite number >= 0"),
        ({"unit": "step"}, "unit is 'step', this kind of run counts 'epoch's"),
        ({"state": {"w": [0.0]}}, "state must map names to tensors"),
        ({"optimizer": None}, "optimizer must be a mapping, got NoneType"),
        ({"torch_rng": torch.zeros(3)}, "torch_rng must be a torch generator state"),
        ({"flip_rng": {"state": 1}}, "flip_rng must be a numpy generator state"),
    ):
        with pytest.raises(SchemaError, match=f"ck.pt: {msg}"):
            check_checkpoint(checkpoint(**change), "ck.pt", "epoch")


def test_a_diverged_step_stops_the_run():
    check_finite_loss({"loss": 1.0}, "step 3")
    check_finite_loss({}, "step 3")
    with pytest.raises(TrainingDivergedError, match="step 3: the training loss became nan"):
        check_finite_loss({"loss": float("nan")}, "step 3")
    check_finite_state({"w": torch.ones(2), "n": torch.tensor([10**6])}, "epoch 1")
    with pytest.raises(TrainingDivergedError, match=r"epoch 1: the weights became non-finite \(b\)"):
        check_finite_state({"w": torch.ones(2), "b": torch.tensor([1.0, math.inf])}, "epoch 1")


def test_number_arg():
    assert number_arg(0, low_open=True)("0.5") == 0.5 and number_arg(1, whole=True)("3") == 3
    for parse, text, msg in (
        (number_arg(0, low_open=True), "0", "must be > 0, got 0.0"),
        (number_arg(1, whole=True), "0", "must be >= 1, got 0"),
        (number_arg(1, whole=True), "1.5", "expected a whole number, got '1.5'"),
        (number_arg(), "nan", "must be a finite number, got 'nan'"),
        (number_arg(), "x", "expected a number, got 'x'"),
    ):
        with pytest.raises(argparse.ArgumentTypeError, match=msg):
            parse(text)
