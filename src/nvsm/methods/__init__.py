"""Pose-estimation methods behind one interface (:mod:`nvsm.methods.base`), registered by name.

Importing this package registers the built-in methods, in the order the benchmark's tables list
them: ``spec`` and ``gene`` (:mod:`nvsm.methods.classifiers`), ``nemo`` (:mod:`nvsm.methods.nemo`)
and ``nvsm`` (:mod:`nvsm.methods.nvsm`). A new method is one module with a registered
:class:`Method` subclass, imported here (``docs/adding-a-method.md``).
"""

# Registration order is the tables' order: the paper's methods first, then anchors.
# isort: off
from nvsm.methods import classifiers, nemo, nvsm  # noqa: F401  (registers the built-in methods)
from nvsm.methods import anchors  # noqa: F401
# isort: on

from nvsm.methods.base import (
    Evaluation,
    Method,
    Predictor,
    Task,
    get_method,
    list_methods,
    pool_methods,
    pose_model_methods,
    register_method,
    trainable_methods,
)

__all__ = [
    "Evaluation",
    "Method",
    "Predictor",
    "Task",
    "get_method",
    "list_methods",
    "pool_methods",
    "pose_model_methods",
    "register_method",
    "trainable_methods",
]
