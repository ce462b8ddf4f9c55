"""The training models' shapes and the car-shaped mesh made from them (nvsm.data.shapes), on
stand-in datasets (only their ``dataset.json`` metadata is read): which models are used, the
refusals, and the on-disk cache of the radial scales (hit, miss on another box, damaged, unwritable).
The mesh built from real models and a ``--mesh car`` run are in ``test_car_mesh.py``."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from nvsm import mesh as M
from nvsm.data import shapes
from nvsm.data.procedural import procedural_instances

BOX = ((-0.22, 0.22), (-0.5, 0.5), (-0.16, 0.16))


def dataset(root: Path, names: list[str], **config) -> SimpleNamespace:
    """What :mod:`nvsm.data.shapes` reads of a :class:`~nvsm.data.format.Dataset`."""
    meta = {"generator": {"instances": {"car": {"train": names, "test": ["never-read"]}}, "config": config}}
    return SimpleNamespace(root=root, meta=meta)


def test_training_names_come_from_the_generator_metadata(tmp_path):
    assert shapes.training_instance_names(dataset(tmp_path, ["a", "b"]), "car") == ["a", "b"]
    with pytest.raises(ValueError, match=r"dataset.json: no training models listed for 'boat'.*--mesh cuboid"):
        shapes.training_instance_names(dataset(tmp_path, ["a"]), "boat")


def test_a_procedural_dataset_rebuilds_its_training_models_only(tmp_path):
    made = {m.spec.name: m for m in procedural_instances("car", seed=4)}
    names = sorted(made)[2:4][::-1]
    got = shapes.training_shapes(dataset(tmp_path, names, procedural=True, seed=4), "car")
    assert len(got) == 2
    for (v, f), name in zip(got, names):
        np.testing.assert_array_equal(v, made[name].vertices)
        np.testing.assert_array_equal(f, made[name].faces)
    with pytest.raises(ValueError, match="cannot be rebuilt here"):
        shapes.training_shapes(dataset(tmp_path, ["no-such-model"], procedural=True, seed=4), "car")


def test_models_that_are_not_installed_are_named_with_how_to_install(tmp_path, monkeypatch):
    monkeypatch.setattr(shapes.A, "list_instances", lambda category: [])
    with pytest.raises(ValueError, match=r"(?s)\['torcs/p406'\] of 'car' are not installed here.*apt-get install"):
        shapes.training_shapes(dataset(tmp_path, ["torcs/p406"]), "car")


@pytest.fixture
def box_models(monkeypatch):
    """The training models are one box, the cuboid itself; counts how often they are read."""
    calls = []
    corners = M.make_cuboid(*BOX, n_vertices=8)
    shape = (corners.vertices.numpy(), corners.faces.numpy())
    monkeypatch.setattr(shapes, "training_shapes", lambda ds, category: calls.append(category) or [shape])
    return calls


def test_the_radial_scales_are_computed_once_and_read_back(tmp_path, box_models):
    ds = dataset(tmp_path, ["a"])
    radial = shapes.mesh_radial_for(ds, "car", BOX, 100, tmp_path / "cache")
    cuboid = M.make_cuboid(*BOX, n_vertices=100)
    corners = M.make_cuboid(*BOX, n_vertices=8)
    direct = M.radial_mean_surface(cuboid, [(corners.vertices.numpy(), corners.faces.numpy())])
    np.testing.assert_allclose(radial, direct, atol=1e-6)  # rounded to 6 places for the cache
    (cached,) = (tmp_path / "cache").glob("car-*.json")
    assert json.loads(cached.read_text())["key"]["models"] == ["a"]
    assert shapes.mesh_radial_for(ds, "car", BOX, 100, tmp_path / "cache") == radial
    assert box_models == ["car"]  # the second time from the cache
    shapes.mesh_radial_for(ds, "car", BOX, 60, tmp_path / "cache")  # another vertex count: another key
    shapes.mesh_radial_for(dataset(tmp_path, ["a", "b"]), "car", BOX, 100, tmp_path / "cache")  # other models
    assert len(box_models) == 3 and len(list((tmp_path / "cache").glob("car-*.json"))) == 3


def test_a_damaged_or_unwritable_cache_only_costs_the_computation(tmp_path, box_models, caplog):
    ds = dataset(tmp_path, ["a"])
    radial = shapes.mesh_radial_for(ds, "car", BOX, 100, tmp_path / "cache")
    (cached,) = (tmp_path / "cache").glob("car-*.json")
    cached.write_text("{not json")
    with caplog.at_level(logging.WARNING, logger="nvsm.data.shapes"):
        assert shapes.mesh_radial_for(ds, "car", BOX, 100, tmp_path / "cache") == radial
    assert "unreadable mesh cache" in caplog.text and len(box_models) == 2
    (tmp_path / "file").write_text("")
    assert shapes.mesh_radial_for(ds, "car", BOX, 100, tmp_path / "file" / "cache") == radial  # cannot mkdir
    assert "cannot cache the mesh" in caplog.text


def test_the_cache_lives_beside_the_assets_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("NVSM_CACHE", str(tmp_path))
    assert shapes.mesh_cache_dir() == tmp_path / "meshes"
