"""The experiments, in one registry: ``nvsm bench``'s profiles, ``nvsm demo`` and ``nvsm demo --real``.

Each experiment is a typed configuration (a dataclass checked when it is made: every section's
settings against its configuration class, :func:`nvsm.experiments.base.check_section`) that resolves
into the runs it trains, each a registered method with its typed configuration objects
(:class:`~nvsm.experiments.base.Run`), trained and evaluated through the method registry
(:meth:`nvsm.methods.Method.fit`, :meth:`nvsm.methods.Method.load`)::

    bench/<profile>   BenchConfig (nvsm/configs/bench/<profile>.yaml): methods x categories x budgets x seeds
    demo/<profile>    DemoProfile: NeMo and NVSM from the same few labels (default, quick)
    demo-real/<prof>  RealDemoProfile: five models of cars measured on real photos (default, quick)
    kitti-protocol/<prof>  ProtocolProfile: NeMo and NVSM from 7/20/50 real KITTI labels (default, short, quick)

Settings an experiment does not name are the library defaults (the configuration classes' own:
one default per setting). :func:`list_experiments` lists the names, :func:`get_experiment` gives
one; every experiment writes its resolved configuration into its output folder as ``config.yaml``
when it starts (:func:`write_experiment_config`).
"""

from __future__ import annotations

import copy
from collections.abc import Callable

from nvsm.experiments.base import Experiment, Run, check_section, write_experiment_config
from nvsm.experiments.bench import PROFILE_DIR, BenchConfig, shipped_profiles
from nvsm.experiments.demo import PROFILES as DEMO_PROFILES
from nvsm.experiments.demo import DemoProfile
from nvsm.experiments.demo_real import PROFILES as REAL_DEMO_PROFILES
from nvsm.experiments.demo_real import RealDemoProfile
from nvsm.experiments.kitti import PROFILES as PROTOCOL_PROFILES
from nvsm.experiments.kitti import ProtocolProfile

__all__ = [
    "BenchConfig",
    "DemoProfile",
    "Experiment",
    "ProtocolProfile",
    "RealDemoProfile",
    "Run",
    "check_section",
    "get_experiment",
    "list_experiments",
    "register_experiment",
    "write_experiment_config",
]

_REGISTRY: dict[str, Callable[[], Experiment]] = {}


def register_experiment(key: str, make: Callable[[], Experiment]) -> None:
    """Register the experiment ``key`` (``<kind>/<name>``); ``make`` builds its configuration
    (called by :func:`get_experiment`, so a profile file is read when it is asked for).

    Raises:
        ValueError: a key that is not ``<kind>/<name>`` or is already registered.
    """
    if key.count("/") != 1 or not all(key.split("/")):
        raise ValueError(f"experiment key must be '<kind>/<name>', got {key!r}")
    if key in _REGISTRY:
        raise ValueError(f"experiment {key!r} is already registered")
    _REGISTRY[key] = make


def list_experiments(kind: str | None = None) -> list[str]:
    """The registered experiments' keys (``<kind>/<name>``), of one ``kind`` when given."""
    return [k for k in _REGISTRY if kind is None or k.split("/")[0] == kind]


def get_experiment(key: str) -> Experiment:
    """The configuration of the registered experiment ``key`` (``bench/small``, ``demo/quick``, ...).

    Raises:
        ValueError: an unknown key (the message lists the known ones).
    """
    if key not in _REGISTRY:
        raise ValueError(f"unknown experiment {key!r} (known: {list_experiments()})")
    return _REGISTRY[key]()


def _register_builtin() -> None:
    for name in shipped_profiles():
        register_experiment(f"bench/{name}", lambda name=name: BenchConfig.load(str(PROFILE_DIR / f"{name}.yaml")))
    for name, prof in DEMO_PROFILES.items():
        register_experiment(f"demo/{name}", lambda prof=prof: copy.deepcopy(prof))
    for name, prof in REAL_DEMO_PROFILES.items():
        register_experiment(f"demo-real/{name}", lambda prof=prof: copy.deepcopy(prof))
    for name, prof in PROTOCOL_PROFILES.items():
        register_experiment(f"kitti-protocol/{name}", lambda prof=prof: copy.deepcopy(prof))


_register_builtin()
