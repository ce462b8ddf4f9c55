"""The shapes of a dataset's training models, and the car-shaped neural mesh made from them.

A rendered dataset (``nvsm data synth``) names its training and test models in its generator
metadata (``generator.instances[category].train``). :func:`training_shapes` loads the training
models only (never the test ones) as the renderer saw them, in the object frame: the installed
assets (:mod:`nvsm.data.assets`) or, for a ``--procedural`` dataset, the same parametric models.
:func:`mesh_radial_for` turns them into the radial scales of :func:`nvsm.mesh.radial_mean_surface`,
cached on disk under ``<nvsm cache>/meshes/`` by a key of everything they depend on, so that the
computation runs once per dataset; the scales are then stored in the model (its
:class:`nvsm.model.ModelConfig`), and a trained run needs neither the assets nor the cache.
"""

from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from nvsm.data import assets as A
from nvsm.data.car_models import list_car_models
from nvsm.data.format import Dataset
from nvsm.data.procedural import procedural_instances
from nvsm.io import WriteError, read_json, write_json
from nvsm.mesh import make_cuboid, radial_mean_surface

log = logging.getLogger(__name__)

SHAPE_VERSION = 1
"""Bumped when :func:`nvsm.mesh.radial_mean_surface` or its settings here change (cache key)."""


def training_instance_names(ds: Dataset, category: str) -> list[str]:
    """The names of the training models of ``category`` in ``ds``'s generator metadata.

    Raises:
        ValueError: the dataset does not list them (not made by ``nvsm data synth``), naming the file.
    """
    inst = ds.meta.get("generator", {}).get("instances", {}).get(category, {})
    names = list(inst.get("train", []))
    if not names:
        raise ValueError(
            f"{ds.root}/dataset.json: no training models listed for {category!r} (generator.instances); "
            "the car-shaped mesh needs a dataset rendered by `nvsm data synth` (or use --mesh cuboid)"
        )
    return names


def training_shapes(ds: Dataset, category: str) -> list[tuple[np.ndarray, np.ndarray]]:
    """``(vertices (N, 3), faces (F, 3))`` of each training model of ``category``, in the object frame.

    Raises:
        ValueError: a listed model is not installed here (naming it and how to install).
    """
    names = training_instance_names(ds, category)
    cfg = ds.meta.get("generator", {}).get("config", {})
    if cfg.get("procedural"):
        meshes = {m.spec.name: m for m in procedural_instances(category, seed=int(cfg.get("seed", 0)))}
    else:
        sources = cfg.get("car_models") if category == "car" else None
        found = list_car_models(sources) if sources else A.list_instances(category)
        specs = {s.name: s for s in found}
        missing = [n for n in names if n not in specs]
        if missing:
            raise ValueError(
                f"{ds.root}: training model(s) {missing[:3]} of {category!r} are not installed here; "
                f"the car-shaped mesh is built from them: {A.install_instructions([category], render=False)}"
            )
        meshes = {n: A.load_instance(specs[n]) for n in names}
    missing = [n for n in names if n not in meshes]
    if missing:
        raise ValueError(f"{ds.root}: training model(s) {missing[:3]} cannot be rebuilt here")
    return [(np.asarray(meshes[n].vertices), np.asarray(meshes[n].faces)) for n in names]


def mesh_cache_dir() -> Path:
    """``<nvsm cache>/meshes`` (beside the assets cache, :func:`nvsm.data.assets.default_cache_dir`)."""
    return A.default_cache_dir().parent / "meshes"


def mesh_radial_for(
    ds: Dataset,
    category: str,
    ranges: Sequence[Sequence[float]],
    n_vertices: int,
    cache_dir: Path | str | None = None,
) -> list[float]:
    """The car-shaped mesh's radial scales (``(V,)``, :func:`nvsm.mesh.radial_mean_surface`) for the
    cuboid ``ranges`` / ``n_vertices`` from the training models of ``category`` in ``ds``; read from
    the cache when it holds them for the same models, box and vertex count."""
    names = training_instance_names(ds, category)
    gen_cfg = ds.meta.get("generator", {}).get("config", {})
    key_src = {
        "version": SHAPE_VERSION,
        "category": category,
        "models": names,
        "procedural": bool(gen_cfg.get("procedural")),
        "seed": int(gen_cfg.get("seed", 0)) if gen_cfg.get("procedural") else None,
        "ranges": [[round(float(x), 7) for x in r] for r in ranges],
        "n_vertices": int(n_vertices),
    }
    key = hashlib.sha256(json.dumps(key_src, sort_keys=True).encode()).hexdigest()[:20]
    path = Path(cache_dir) if cache_dir is not None else mesh_cache_dir()
    path = path / f"{category}-{key}.json"
    if path.is_file():
        try:
            cached = read_json(path, what="mesh cache")
            if cached.get("key") == key_src:
                return [float(x) for x in cached["radial"]]
        except (ValueError, KeyError, AttributeError):
            log.warning("%s: unreadable mesh cache, recomputing", path)
    cuboid = make_cuboid(*ranges, n_vertices=n_vertices)
    log.info("car-shaped mesh: the mean surface of %d training models of %s", len(names), category)
    radial = [round(float(x), 6) for x in radial_mean_surface(cuboid, training_shapes(ds, category))]
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        write_json(path, {"key": key_src, "radial": radial}, what="mesh cache", indent=None)
    except (OSError, WriteError) as exc:  # the cache is an optimisation only
        log.warning("%s: cannot cache the mesh (%s)", path, exc)
    return radial
