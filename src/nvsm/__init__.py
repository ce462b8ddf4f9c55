"""nvsm: Neural View Synthesis and Matching (NeurIPS 2021) for semi-supervised few-shot 3D pose.

The Python API (:mod:`nvsm.api`)::

    import nvsm

    run = nvsm.load_run("runs/demo/nvsm")                 # a run folder or its model.pt
    pose = run.predict(image, box=(x0, y0, x1, y1))       # PIL image / HxWx3 uint8 array / path
    metrics = nvsm.evaluate(run, "data/synth", "test")    # the dict `nvsm eval` writes

* :func:`load_run` -- a NeMo or NVSM run, as a :class:`LoadedRun`;
* :meth:`LoadedRun.predict` -- a :class:`PosePrediction` per image: azimuth, elevation, theta
  (radians, PASCAL3D+'s viewpoint relative to the ray through the box centre), distance, confidence,
  failed and the 3x3 rotation in the photo's camera frame;
* :func:`evaluate` -- pose metrics of a run on a dataset split.

Modules: :mod:`nvsm.geometry` (pose conventions, projection, crops, metrics), :mod:`nvsm.mesh` (the
neural cuboid), :mod:`nvsm.render` (the differentiable feature rasteriser), :mod:`nvsm.model`,
:mod:`nvsm.train` and :mod:`nvsm.nvsm` (training), :mod:`nvsm.data` (datasets).
"""

from nvsm.api import LoadedRun, PosePrediction, evaluate, load_run
from nvsm.version import __version__

__all__ = ["LoadedRun", "PosePrediction", "__version__", "evaluate", "load_run"]
