"""nvsm: Neural View Synthesis and Matching (NeurIPS 2021) for semi-supervised few-shot 3D pose.

The Python API (:mod:`nvsm.api`)::

    import nvsm

    run = nvsm.load_run("runs/demo/nvsm")                 # a run folder or its model.pt
    pose = run.predict(image, box=(x0, y0, x1, y1))       # PIL image / HxWx3 uint8 array / path
    metrics = nvsm.evaluate(run, "data/synth", "test")    # the dict `nvsm eval` writes
    run = nvsm.fit("run.yaml", out="runs/car")            # train as `nvsm train --config run.yaml`, load

* :func:`load_run` -- a NeMo, NVSM or anchors run, as a :class:`LoadedRun`;
* :meth:`LoadedRun.predict` -- a :class:`PosePrediction` per image: azimuth, elevation, theta
  (radians, PASCAL3D+'s viewpoint relative to the ray through the box centre), distance, confidence,
  failed and the 3x3 rotation in the photo's camera frame;
* :func:`evaluate` -- pose metrics of a run on a dataset split;
* :func:`fit` -- train a run from a :class:`nvsm.config.RunConfig`, a dict of run-file sections or a
  YAML run file (one code path with ``nvsm train``) and return it loaded (named ``fit`` because
  :mod:`nvsm.train` is a module).

Modules: :mod:`nvsm.geometry` (pose conventions, projection, crops, metrics), :mod:`nvsm.mesh` (the
neural cuboid), :mod:`nvsm.render` (the differentiable feature rasteriser), :mod:`nvsm.model`,
:mod:`nvsm.train` and :mod:`nvsm.nvsm` (training), :mod:`nvsm.data` (datasets).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from nvsm.version import __version__

if TYPE_CHECKING:  # for type checkers and IDEs; at run time the API loads on first use
    from nvsm.api import LoadedRun, PosePrediction, evaluate, fit, load_run

_LAZY = {
    "LoadedRun": "nvsm.api",
    "PosePrediction": "nvsm.api",
    "evaluate": "nvsm.api",
    "fit": "nvsm.api",
    "load_run": "nvsm.api",
}
"""The API's names and the module each comes from. ``import nvsm`` stays light (no torch), so
``nvsm --help`` and tools that only need :mod:`nvsm.version` or :mod:`nvsm.io` start fast; the first
use of one of these names (``nvsm.load_run``, ``from nvsm import load_run``) imports :mod:`nvsm.api`."""

__all__ = ["LoadedRun", "PosePrediction", "__version__", "evaluate", "fit", "load_run"]


def __getattr__(name: str) -> Any:
    """PEP 562: import an API name's module on first use and keep the name in this module.

    Raises:
        AttributeError: ``name`` is not part of the API.
    """
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later look-ups do not come here again
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
