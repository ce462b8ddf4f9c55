"""nvsm: Neural View Synthesis and Matching (NeurIPS 2021) for semi-supervised few-shot 3D pose.

Modules: :mod:`nvsm.geometry` (pose conventions, projection, metrics), :mod:`nvsm.mesh` (the
neural cuboid), :mod:`nvsm.render` (the differentiable feature rasteriser).
"""

__version__ = "0.1.0"
