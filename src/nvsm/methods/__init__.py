"""Pose-estimation methods behind one interface (:mod:`nvsm.methods.base`), registered by name.

Importing this package registers the built-in methods, in the order the benchmark's tables list
them: ``spec`` and ``gene`` (:mod:`nvsm.methods.classifiers`), ``nemo`` (:mod:`nvsm.methods.nemo`)
and ``nvsm`` (:mod:`nvsm.methods.nvsm`). A new method is one module with a registered
:class:`Method` subclass, imported here (``docs/adding-a-method.md``).
"""

from nvsm.methods import (  # noqa: F401  (registers the built-in methods)
    anchors,  # noqa: F401,I001  (after them: the tables list the paper's methods first)
    classifiers,
    nemo,
    nvsm,
)
from nvsm.methods.base import (
    Evaluation,
    Method,
    Predictor,
    Task,
    get_method,
    list_methods,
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
    "pose_model_methods",
    "register_method",
    "trainable_methods",
]
